"""Raw frame decoding, shared by every camera backend.

Whatever the camera (gphoto2 on a real rig, the simulated sensor writing DNG), a frame reaches the
rest of btfrig through :func:`decode_raw`: LibRaw via rawpy, with every processing step that would
break linearity switched off (see PITFALLS: ``adjust_maximum_thr=0``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import rawpy
from btfrig.rig.base import RawFrame

from btfrig.core.io import FileFormatError, open_regular
from btfrig.core.limits import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE_PX


class RawDecodeError(FileFormatError):
    """A raw file that LibRaw cannot read, or that is not a Bayer mosaic."""


class Camera(Protocol):
    """A camera backend: expose once, write the raw file to ``path``, return it decoded."""

    def connect(self) -> str:
        """Find and open the camera; returns its description."""
        ...

    def capture(self, exposure_s: float, path: Path) -> RawFrame: ...

    def close(self) -> None: ...


def open_raw(path: Path) -> rawpy.RawPy:
    """LibRaw opened on a raw file and unpacked, after checking what it declares: the raw
    image's size is bounded (MAX_IMAGE_PIXELS) before LibRaw allocates it, so a damaged or
    crafted file cannot exhaust memory. Symlinks, FIFOs and devices are refused."""
    with open_regular(path):
        pass
    raw = rawpy.RawPy()
    try:
        raw.open_file(str(path))
        s = raw.sizes
        if not (0 < s.raw_width <= MAX_IMAGE_SIDE_PX and 0 < s.raw_height <= MAX_IMAGE_SIDE_PX
                and s.raw_width * s.raw_height <= MAX_IMAGE_PIXELS):
            raise RawDecodeError(f"{path}: raw image of {s.raw_width} x {s.raw_height} px (refused)")
        raw.unpack()
    except BaseException:
        raw.close()
        raise
    return raw


def decode_raw(path: Path, exposure_s: float | None = None) -> RawFrame:
    """Read a raw file (DNG or a camera's native RAW) into a :class:`RawFrame`."""
    path = Path(path)
    try:
        with open_raw(path) as raw:
            if raw.raw_type != rawpy.RawType.Flat or raw.num_colors < 3:
                raise RawDecodeError(f"{path}: not a Bayer raw file (type {raw.raw_type}, {raw.num_colors} colours)")
            mosaic = raw.raw_image_visible.copy()
            colors = raw.raw_colors_visible.astype(np.uint8)
            black = np.asarray(raw.black_level_per_channel, dtype=np.float64)
            white = int(raw.white_level)
            pattern = "".join(chr(raw.color_desc[c]) for c in raw.raw_pattern.flatten())
    except rawpy.LibRawError as exc:
        raise RawDecodeError(f"{path}: LibRaw cannot decode it ({type(exc).__name__}: {exc})") from None
    except NotImplementedError as exc:      # rawpy: a colour filter layout it does not describe
        raise RawDecodeError(f"{path}: unsupported colour filter layout ({exc})") from None
    if mosaic.ndim != 2 or colors.shape != mosaic.shape or black.size < 3 or int(colors.max(initial=0)) >= black.size:
        raise RawDecodeError(f"{path}: mosaic {mosaic.shape}, colours {colors.shape} and {black.size} black levels "
                             "do not describe one Bayer image")
    if white <= float(black.max()):
        raise RawDecodeError(f"{path}: white level {white} is not above black level {black.tolist()}")
    return RawFrame(mosaic=mosaic, colors=colors, black_level=black, white_level=white,
                    exposure_s=float(exposure_s) if exposure_s is not None else float("nan"),
                    path=path, meta={"pattern": pattern})


def normalized_mosaic(frame: RawFrame) -> np.ndarray:
    """The mosaic as float32 in [0, 1]: (raw - black) / (white - black), per colour channel."""
    black = frame.black_level[frame.colors]
    return ((frame.mosaic.astype(np.float32) - black) / (frame.white_level - black)).astype(np.float32)


def demosaic_linear(frame: RawFrame) -> np.ndarray:
    """Demosaic with LibRaw into linear RGB, float32, scaled like :func:`normalized_mosaic`.

    No white balance, no colour matrix (raw colour space), no gamma, no brightening, no flip:
    the output is linear in the raw values.
    """
    try:
        with open_raw(frame.path) as raw:
            rgb = raw.postprocess(
                demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR,
                output_color=rawpy.ColorSpace.raw, gamma=(1, 1), no_auto_bright=True,
                output_bps=16, use_camera_wb=False, use_auto_wb=False, user_wb=[1.0, 1.0, 1.0, 1.0],
                adjust_maximum_thr=0.0, user_flip=0, highlight_mode=rawpy.HighlightMode.Clip)
    except rawpy.LibRawError as exc:
        raise RawDecodeError(f"{frame.path}: LibRaw cannot decode it ({type(exc).__name__}: {exc})") from None
    except NotImplementedError as exc:
        raise RawDecodeError(f"{frame.path}: unsupported colour filter layout ({exc})") from None
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[:2] != frame.mosaic.shape:
        raise RawDecodeError(f"{frame.path}: demosaiced to {rgb.shape}, expected {frame.mosaic.shape + (3,)} "
                             "(not an RGB Bayer image)")
    out = rgb.astype(np.float32)
    out /= 65535.0                  # (in place: the same quotients, one image allocated)
    return out


def saturated_mask(frame: RawFrame, margin: float = 0.0) -> np.ndarray:
    """Per output pixel: True where any raw sample in its 3x3 neighbourhood is at the white level
    (demosaicing mixes those neighbours, so the RGB value there is not trustworthy)."""
    sat = frame.mosaic >= (frame.white_level - margin)
    p = np.pad(sat, 1, mode="edge")
    h, w = sat.shape
    out = np.zeros_like(sat)
    for dy in range(3):
        for dx in range(3):
            out |= p[dy:dy + h, dx:dx + w]
    return out
