"""What an untrusted file says about its size, read before it is decoded.

An image or an archive from outside can declare a size its bytes do not justify: a 187 KB PNG of
40 000 x 40 000 px, a zip member that inflates 1000-fold. The decoders (OpenCV, OpenEXR, zlib)
allocate what the header declares, so the header is read here first, by a few lines of parsing
that allocate nothing, and a declared size beyond the caller's bound is refused
(:class:`~btfrig.core.io.FileFormatError` naming the file) before any decoder runs:

- :func:`image_size`: width and height from a PNG (IHDR), JPEG (the SOFn segment), Radiance HDR
  (the resolution line), OpenEXR (``dataWindow``; multi-part, tiled and deep files are refused)
  or TIFF header (the first image's ImageWidth and ImageLength; BigTIFF refused), without
  decoding (:func:`image_kind`: the kind a file name's suffix says);
- :class:`CheckedZip`: a zip archive whose every member name is a plain relative path (no
  zip-slip: absolute, ``..``, backslashes, drive letters), not encrypted, of a compression method
  the standard library decodes, of a bounded declared size and (for large members) compression
  ratio; members are
  read with a bound on the bytes actually inflated, and a corrupt member is a
  :class:`FileFormatError`, not a zlib traceback.
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from typing import BinaryIO

from btfrig.core.io import FileFormatError, relative_parts

#: Compression methods the zipfile module decodes: stored, deflate, bzip2, lzma.
ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate", zipfile.ZIP_BZIP2: "bzip2",
               zipfile.ZIP_LZMA: "lzma"}
#: A member larger than this (declared) must not inflate more than MAX_ZIP_RATIO-fold.
ZIP_RATIO_FREE_BYTES = 1 << 20
MAX_ZIP_RATIO = 200
#: Channels of an OpenEXR image read.
MAX_EXR_CHANNELS = 16
#: Members of one archive.
MAX_ZIP_MEMBERS = 1_000_000


def _png(data: bytes, name) -> tuple[int, int]:
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise FileFormatError(f"{name}: a PNG without its IHDR header (truncated or damaged)")
    w, h = struct.unpack(">II", data[16:24])
    return w, h


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg(data: bytes, name) -> tuple[int, int]:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise FileFormatError(f"{name}: a JPEG whose segments are damaged (byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:                       # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            break                                # end of image / start of scan before any frame header
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in _SOF:
            if i + 9 > n or length < 8:
                break
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    raise FileFormatError(f"{name}: a JPEG without a frame header (truncated or damaged)")


def _hdr(data: bytes, name) -> tuple[int, int]:
    head = data[:65536]
    end = head.find(b"\n\n")
    if end < 0:
        raise FileFormatError(f"{name}: a Radiance HDR file whose header does not end in its first 64 KiB")
    line = head[end + 2:].split(b"\n", 1)[0].split()
    if len(line) != 4 or {line[0][1:], line[2][1:]} != {b"X", b"Y"} or not all(x[:1] in b"+-" for x in line[::2]):
        raise FileFormatError(f"{name}: a Radiance HDR file without a resolution line (got {b" ".join(line[:4])[:40]!r})")
    try:
        a, b = int(line[1]), int(line[3])
    except ValueError:
        raise FileFormatError(f"{name}: a Radiance HDR resolution that is not two integers") from None
    return (a, b) if line[0][1:] == b"X" else (b, a)


def _exr(data: bytes, name) -> tuple[int, int]:
    if len(data) < 8:
        raise FileFormatError(f"{name}: an OpenEXR file shorter than its header")
    (flags,) = struct.unpack("<I", data[4:8])
    if flags & 0x1000 or flags & 0x800:
        raise FileFormatError(f"{name}: a multi-part or deep OpenEXR file (a single-part scanline image is expected)")
    if flags & 0x200:
        raise FileFormatError(f"{name}: a tiled OpenEXR file (a scanline image is expected)")
    i, n, window = 8, len(data), None
    while True:
        end = data.find(b"\0", i, i + 256)
        if end < 0:
            raise FileFormatError(f"{name}: an OpenEXR header that is damaged (attribute name at byte {i})")
        attr = data[i:end]
        if not attr:
            break                                # the header's end
        tend = data.find(b"\0", end + 1, end + 257)
        if tend < 0 or tend + 5 > n:
            raise FileFormatError(f"{name}: an OpenEXR header that is damaged (attribute {attr[:40]!r})")
        (size,) = struct.unpack("<i", data[tend + 1:tend + 5])
        start = tend + 5
        if size < 0 or start + size > n:
            raise FileFormatError(f"{name}: OpenEXR attribute {attr[:40]!r} of {size} bytes does not fit the file")
        if attr == b"dataWindow":
            if size != 16:
                raise FileFormatError(f"{name}: OpenEXR dataWindow of {size} bytes (16 expected)")
            window = struct.unpack("<4i", data[start:start + 16])
        elif attr == b"channels":
            # chlist: per channel a name, then 16 bytes (type, linear, reserved, x and y sampling)
            j, count = start, 0
            while j < start + size and data[j] != 0:
                k = data.find(b"\0", j, start + size)
                if k < 0:
                    break
                j, count = k + 17, count + 1
            if count > MAX_EXR_CHANNELS:
                raise FileFormatError(f"{name}: an OpenEXR image of {count} channels (at most {MAX_EXR_CHANNELS} are read)")
        i = start + size
    if window is None:
        raise FileFormatError(f"{name}: an OpenEXR header without a dataWindow")
    x0, y0, x1, y1 = window
    return x1 - x0 + 1, y1 - y0 + 1


def _tiff(data: bytes, name) -> tuple[int, int]:
    """ImageWidth (256) and ImageLength (257) of the first image file directory (TIFF 6.0 sec. 2:
    the header's byte order and IFD offset, then 12-byte entries of tag, type, count, value)."""
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None or len(data) < 8:
        raise FileFormatError(f"{name}: not a TIFF file (it starts with {data[:8]!r})")
    (magic, at) = struct.unpack(order + "HI", data[2:8])
    if magic != 42:
        raise FileFormatError(f"{name}: a TIFF of version {magic} (BigTIFF is not read)")
    if at + 2 > len(data):
        raise FileFormatError(f"{name}: a TIFF whose first directory lies beyond its {len(data)} bytes")
    (count,) = struct.unpack(order + "H", data[at:at + 2])
    size: dict[int, int] = {}
    for k in range(min(count, 4096)):
        e = at + 2 + 12 * k
        if e + 12 > len(data):
            break
        tag, kind, n = struct.unpack(order + "HHI", data[e:e + 8])
        if tag in (256, 257) and n == 1 and kind in (3, 4):
            size[tag] = struct.unpack(order + ("H" if kind == 3 else "I"), data[e + 8:e + (10 if kind == 3 else 12)])[0]
    if 256 not in size or 257 not in size:
        raise FileFormatError(f"{name}: a TIFF without its image width and length (damaged)")
    return size[256], size[257]


_PARSERS = {"png": _png, "jpg": _jpeg, "hdr": _hdr, "exr": _exr, "tif": _tiff}
_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpg": b"\xff\xd8", "exr": b"\x76\x2f\x31\x01"}
_SUFFIX_KIND = {".png": "png", ".jpg": "jpg", ".jpeg": "jpg", ".hdr": "hdr", ".pic": "hdr", ".exr": "exr",
                ".tif": "tif", ".tiff": "tif"}


def image_kind(name) -> str | None:
    """The image kind (png, jpg, hdr, exr, tif) a file name's suffix says; None for another."""
    return _SUFFIX_KIND.get("." + str(name).rsplit(".", 1)[-1].lower()) if "." in str(name) else None


def image_size(data: bytes, kind: str, name) -> tuple[int, int]:
    """(width, height) an image file's header declares (``kind``: png, jpg, hdr, exr, tif), read
    without decoding; a file that is not of its kind, or whose header is damaged, is a
    :class:`FileFormatError` naming ``name``."""
    magic = _MAGIC.get(kind)
    if magic is not None and not data.startswith(magic):
        raise FileFormatError(f"{name}: not a {kind.upper()} file (it starts with {data[:8]!r})")
    if kind == "hdr" and not data.startswith((b"#?RADIANCE", b"#?RGBE")):
        raise FileFormatError(f"{name}: not a Radiance HDR file (it starts with {data[:10]!r})")
    return _PARSERS[kind](data, name)


def check_image_size(data: bytes, kind: str, name, max_side: int, max_pixels: int) -> tuple[int, int]:
    """:func:`image_size`, refused unless both sides are in [1, ``max_side``] and the pixel count
    is at most ``max_pixels``: what a decoder may be asked to allocate."""
    w, h = image_size(data, kind, name)
    if not (1 <= w <= max_side and 1 <= h <= max_side and w * h <= max_pixels):
        raise FileFormatError(f"{name}: its header declares {w} x {h} px; at most {max_side} px a side and "
                              f"{max_pixels} px are read (refused before decoding)")
    return w, h


class CheckedZip:
    """A zip archive from outside, checked before a member is inflated (see the module).

    ``names``: the members that are files, in the archive's order; :meth:`read` returns one
    member's bytes, at most ``max_member_bytes``."""

    def __init__(self, f: BinaryIO, where, max_member_bytes: int, max_ratio: float | None = MAX_ZIP_RATIO):
        self.where = where
        self.max_member_bytes = int(max_member_bytes)
        self.max_ratio = max_ratio
        try:
            self.zip = zipfile.ZipFile(f)
            infos = self.zip.infolist()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, struct.error) as exc:
            raise FileFormatError(f"{where}: not a readable zip archive ({exc})") from None
        if len(infos) > MAX_ZIP_MEMBERS:
            raise FileFormatError(f"{where}: {len(infos)} members (at most {MAX_ZIP_MEMBERS} are read)")
        self.infos: dict[str, zipfile.ZipInfo] = {}
        for info in infos:
            name = info.filename
            relative_parts(name.rstrip("/") if name.endswith("/") else name, f"{where}: member")
            if name.endswith("/"):
                continue
            if name in self.infos:
                raise FileFormatError(f"{where}: member {name!r} appears twice")
            self.infos[name] = info
        self.names = list(self.infos)

    def check(self, name: str) -> zipfile.ZipInfo:
        """The member ``name``, refused if it cannot be read safely (encrypted, an unknown method,
        a declared size or ratio beyond the bounds)."""
        info = self.infos.get(name)
        where = f"{self.where}: member {name!r}"
        if info is None:
            raise FileFormatError(f"{where} is not in the archive")
        if info.flag_bits & 0x1:
            raise FileFormatError(f"{where} is encrypted (refused)")
        if info.compress_type not in ZIP_METHODS:
            raise FileFormatError(f"{where} uses compression method {info.compress_type}; only "
                                  f"{', '.join(ZIP_METHODS.values())} are read")
        if info.file_size > self.max_member_bytes:
            raise FileFormatError(f"{where} declares {info.file_size} bytes (at most {self.max_member_bytes} are read)")
        if self.max_ratio is not None and info.file_size > ZIP_RATIO_FREE_BYTES \
                and info.file_size > self.max_ratio * max(1, info.compress_size):
            raise FileFormatError(f"{where} inflates {info.file_size} bytes from {info.compress_size} (more than "
                                  f"{self.max_ratio:g}-fold: refused as a zip bomb)")
        return info

    def read(self, name: str) -> bytes:
        info = self.check(name)
        where = f"{self.where}: member {name!r}"
        try:
            with self.zip.open(info) as m:
                # in blocks: a read of the declared size at once would allocate it whatever the
                # archive holds
                parts, got = [], 0
                while got <= info.file_size:
                    block = m.read(min(1 << 20, info.file_size + 1 - got))
                    if not block:
                        break
                    parts.append(block)
                    got += len(block)
                data = b"".join(parts)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError, ValueError,
                struct.error, LookupError) as exc:
            raise FileFormatError(f"{where} cannot be read ({type(exc).__name__}: {exc})") from None
        if len(data) > info.file_size:
            raise FileFormatError(f"{where} inflates to more than the {info.file_size} bytes it declares")
        return data

    def close(self) -> None:
        self.zip.close()


def read_npy(data: bytes, where, name: str = "the array") -> "np.ndarray":
    """One ``.npy`` array (``np.save``) from bytes read from outside, without pickle: the header is
    read first, and an array declaring more bytes than ``data`` holds (numpy would allocate what
    the header declares) or an object dtype is refused (:class:`FileFormatError` naming ``where``
    and ``name``). The caller bounds ``data`` (a bounded read)."""
    import io

    import numpy as np
    from numpy.lib import format as npformat

    buf = io.BytesIO(data)
    try:
        version = npformat.read_magic(buf)
        if version == (1, 0):
            shape, _, dtype = npformat.read_array_header_1_0(buf)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = npformat.read_array_header_2_0(buf)
        else:
            raise ValueError(f"format version {version}")
    except (ValueError, SyntaxError, TypeError, EOFError) as exc:
        raise FileFormatError(f"{where}: {name} has no readable .npy header ({exc})") from None
    if dtype.hasobject:
        raise FileFormatError(f"{where}: {name} is unreadable here: it holds Python objects (refused: no pickle)")
    n = 1
    for s in shape:
        n *= int(s)
    if n * dtype.itemsize > len(data) - buf.tell():
        raise FileFormatError(f"{where}: {name} declares {tuple(shape)} {dtype} "
                              f"({n * dtype.itemsize} bytes) but holds {len(data) - buf.tell()}")
    buf.seek(0)
    try:
        return np.load(buf, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FileFormatError(f"{where}: {name} cannot be read ({exc})") from None


def read_npz(f: BinaryIO, where, max_member_bytes: int, max_ratio: float | None = MAX_ZIP_RATIO) -> dict:
    """The arrays of an ``.npz`` file (``np.savez``) from outside, without pickle: the archive is
    a :class:`CheckedZip`, and each member is read by :func:`read_npy` (its header first)."""
    z = CheckedZip(f, where, max_member_bytes, max_ratio)
    out = {}
    try:
        for name in z.names:
            if not name.endswith(".npy"):
                raise FileFormatError(f"{where}: member {name!r} is not an .npy array")
            out[name[:-4]] = read_npy(z.read(name), where, f"member {name!r}")
    finally:
        z.close()
    return out
