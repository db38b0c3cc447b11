"""Atomic file I/O: every file btfrig writes is written whole or not at all.

A file is written to a temporary name beside its destination (``.NAME.tmp-PID...``), flushed and
fsynced, renamed over the destination, and the directory is fsynced, so a power cut or a kill -9
leaves either the old file or the new one, never a torn one. Temporary names match
:data:`TEMP_GLOB`; a later run removes those a killed run left behind.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from btfrig.core.errors import InputError, NoSpace

#: Glob of the temporary files the atomic writers create (to clean up after a killed run).
TEMP_GLOB = ".*.tmp-*"

#: errno values that mean "the disk (or the quota, or the file size limit) is full": a write that
#: fails with one of these is resumable once space is freed (exit code 4), never a device fault.
NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})

#: Integers in JSON from outside longer than this are refused (no number btfrig reads needs more).
MAX_JSON_INT_DIGITS = 40


class FileFormatError(InputError):
    """A data file (EXR, raw, JSON) that cannot be read or does not hold what it should."""


class DiskFull(NoSpace):
    """A write failed because the disk, the quota or the file size limit is exhausted."""


def is_no_space(exc: BaseException) -> bool:
    """True for an OSError meaning the disk, the quota or the file size limit is exhausted."""
    return isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS


_NO_SPACE_HINT = {errno.ENOSPC: "free disk space", errno.EDQUOT: "free space or raise the disk quota",
                  errno.EFBIG: "raise the file size limit (ulimit -f)"}


def no_space_error(exc: OSError, what: str | os.PathLike = "") -> DiskFull:
    """The :class:`DiskFull` to raise for an ENOSPC / EFBIG / EDQUOT ``exc`` (naming the file
    and what to do about it)."""
    where = str(what or getattr(exc, "filename", "") or "")
    name = errno.errorcode.get(exc.errno, str(exc.errno))
    return DiskFull(f"{where + ': ' if where else ''}cannot write, {exc.strerror or os.strerror(exc.errno)} "
                    f"({name}); {_NO_SPACE_HINT.get(exc.errno, 'free space')}")


def _refused_link(path, what: str) -> FileFormatError:
    return FileFormatError(f"{path}: is a symbolic link (refused: the files of {what} must be its own)")


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, for messages (a directory, a FIFO, a device, ...)."""
    return ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else
            "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else
            "a special file")


def _checked_fd(fd: int, path, what: str) -> int:
    """``fd`` if it is a regular file (then made blocking), else closed and refused."""
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileFormatError(f"{path}: {file_kind(st.st_mode)}, not a regular file of {what} (refused)")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _open_regular(path: Path, what: str = "a btfrig folder") -> int:
    """An fd of ``path`` opened for reading if it is a regular file, not through a symlink.

    A FIFO, a device or a socket would block or never end; a symlink could point anywhere:
    both are refused (:class:`FileFormatError`) before a byte is read (O_NONBLOCK, then fstat)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise _refused_link(path, what) from None
        raise
    return _checked_fd(fd, path, what)


def open_named(path: Path, what: str) -> int:
    """An fd for reading a file the user named (a link to it is followed, as for a config), if
    it is a regular file: a FIFO or a device is refused without blocking (O_NONBLOCK, fstat)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except IsADirectoryError:
        raise FileFormatError(f"{path}: a directory, not a file") from None
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            raise FileFormatError(f"{path}: not a regular file of {what} (refused)") from None
        raise
    return _checked_fd(fd, path, what)


def relative_parts(rel: str, where) -> list[str]:
    """The components of a folder-relative name from a file (a record, an index, an archive):
    plain names only (no absolute path, ``..``, ``.``, empty part, backslash or NUL), else a
    :class:`FileFormatError` naming ``where``."""
    drive = len(rel) >= 2 and rel[1] == ":" and rel[0].isalpha() and rel[2:3] in ("", "/") \
        if isinstance(rel, str) else False
    if not isinstance(rel, str) or not rel or "\x00" in rel or "\\" in rel or rel.startswith("/") or drive:
        raise FileFormatError(f"{where}: {rel!r} is not a plain relative path inside the folder (refused)")
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise FileFormatError(f"{where}: {rel!r} is not a plain relative path inside the folder (refused)")
    return parts


def open_inside(root: Path, rel: str, what: str | None = None, directory_is_missing: bool = False) -> int:
    """An fd for reading the regular file ``rel`` inside the folder ``root`` (the checked open).

    Every component below ``root`` is opened relative to its parent's fd with O_NOFOLLOW
    (openat), so no symbolic link anywhere inside the folder is followed, not even looked up
    through; the file itself is opened O_NONBLOCK and fstat'ed, so a FIFO or a device is refused
    without blocking. ``root`` itself is the folder the user named (a link to it is followed).
    Raises :class:`FileFormatError` (a link, a special file, a name leaving the folder) or
    FileNotFoundError (with ``directory_is_missing``, IsADirectoryError for a directory)."""
    root = Path(root)
    what = what or f"the folder {root}"
    parts = relative_parts(rel, root)
    dfd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        for i, part in enumerate(parts[:-1]):
            try:
                nfd = os.open(part, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                              dir_fd=dfd)
            except OSError as exc:
                here = root.joinpath(*parts[:i + 1])
                if exc.errno == errno.ELOOP:
                    raise _refused_link(here, what) from None
                if exc.errno == errno.ENOTDIR:
                    if stat.S_ISLNK(os.lstat(part, dir_fd=dfd).st_mode):
                        raise _refused_link(here, what) from None
                    raise FileNotFoundError(errno.ENOENT, "a file where a folder should be", str(here)) from None
                raise
            os.close(dfd)
            dfd = nfd
        path = root / rel
        try:
            fd = os.open(parts[-1], os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, dir_fd=dfd)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise _refused_link(path, what) from None
            if exc.errno in (errno.ENXIO, errno.EISDIR):
                raise FileFormatError(f"{path}: not a regular file of {what} (refused)") from None
            raise
    finally:
        os.close(dfd)
    if directory_is_missing and stat.S_ISDIR(os.fstat(fd).st_mode):
        os.close(fd)
        raise IsADirectoryError(errno.EISDIR, "a directory", str(root / rel))
    return _checked_fd(fd, root / rel, what)


#: ``openat2`` (Linux 5.6): the syscall number, the same on every architecture of the unified
#: table (x86_64, aarch64, riscv64, ...), and its RESOLVE_ flags (linux/openat2.h)
_SYS_OPENAT2 = 437
_RESOLVE_NO_XDEV, _RESOLVE_NO_MAGICLINKS, _RESOLVE_NO_SYMLINKS, _RESOLVE_BENEATH = 0x01, 0x02, 0x04, 0x08
_OPENAT2: list = []          # [the libc syscall function] once probed, [None] where unusable


def _openat2_call():
    """libc's ``syscall`` for ``openat2``, or None where it is not there (not Linux, an
    architecture outside the unified table, no ctypes)."""
    if not _OPENAT2:
        fn = None
        try:
            import ctypes
            import platform
            import sys

            if sys.platform.startswith("linux") and platform.machine() in ("x86_64", "aarch64", "arm64", "riscv64",
                                                                              "ppc64le", "s390x", "loongarch64"):
                fn = ctypes.CDLL(None, use_errno=True).syscall
                fn.restype = ctypes.c_long
                fn = (fn, ctypes)
        except (ImportError, OSError, AttributeError):
            fn = None
        _OPENAT2.append(fn)
    return _OPENAT2[0]


#: a relative name of plain components in the portable file name character set (checked without
#: splitting it; any other name goes through :func:`relative_parts`)
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_.-]+(?:/[A-Za-z0-9_.-]+)*\Z")


def read_fd_bounded(fd: int, size: int, limit: int) -> bytes:
    """The bytes of an open regular file whose ``fstat`` size is ``size``: one read of ``size + 1``
    (a file that grew is noticed), more only when that did not return exactly ``size`` bytes,
    never more than ``limit + 1`` in all (the caller refuses ``len > limit``)."""
    data = os.read(fd, size + 1)
    if len(data) == size:
        return data
    parts, total = [data], len(data)
    while total <= limit:
        more = os.read(fd, min(1 << 22, limit + 1 - total))
        if not more:
            break
        parts.append(more)
        total += len(more)
    return b"".join(parts)


class FolderReader:
    """The checked open (:func:`open_inside`) of many files inside one folder, at one system
    call a file: for the chunk files of a store (thousands of files of a few KB, each in its own
    chain of directories, where a walk component by component costs seven calls a file).

    The folder's root is opened once (``root`` is the folder the user named: a link to it is
    followed, as by :func:`open_inside`) and every file is opened relative to that held fd:

    - with ``openat2`` (Linux >= 5.6), one call per file with RESOLVE_BENEATH |
      RESOLVE_NO_SYMLINKS | RESOLVE_NO_MAGICLINKS and O_NOFOLLOW: the kernel refuses a symbolic
      link at any component (leaf included) and any resolution leaving the root, checked at
      lookup time, component by component, inside the one call. A link swapped in for a
      directory at any moment is either not there when the lookup passes it or refused (ELOOP);
      there is no window between a check and a use, and no directory fd is held between files.
    - elsewhere (an older kernel, a sandbox refusing the call: ENOSYS, EPERM), component by
      component as :func:`open_inside` does (openat with O_NOFOLLOW | O_DIRECTORY), each
      directory's fd kept in a cache of at most ``max_dirs`` (least recently used closed: a store
      of one chunk per image has a directory per image, and a cache without a bound ran out of
      file descriptors at the usual limit of 1024). A cached fd names the directory inode that was
      verified when it was opened: a link put in its place later is never looked at (the name is
      not resolved again), and the files read are in that real directory, wherever it has since
      been moved (a directory the folder's writer could move, never a link's target).

    In both ways the file itself is opened O_NONBLOCK and fstat'ed: a FIFO, a device or a socket
    is refused without blocking, and :meth:`read` refuses a file larger than its bound.
    Thread-safe (the fallback's cache is locked)."""

    def __init__(self, root: Path, what: str | None = None, max_dirs: int = 64, use_openat2: bool = True):
        import threading
        from collections import OrderedDict

        self.root = Path(root)
        self.what = what or f"the folder {self.root}"
        self.max_dirs = max(1, int(max_dirs))
        self._root_fd = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        self._dirs: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        call = _openat2_call() if use_openat2 else None
        self._how = None
        if call is not None:
            import struct

            fn, ctypes = call
            self._sys = fn
            self._c_long = ctypes.c_long
            self._get_errno = ctypes.get_errno
            flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
            self._how = ctypes.create_string_buffer(
                struct.pack("=QQQ", flags, 0, _RESOLVE_BENEATH | _RESOLVE_NO_SYMLINKS | _RESOLVE_NO_MAGICLINKS), 24)
            self._args = (ctypes.c_long(_SYS_OPENAT2), ctypes.c_long(self._root_fd))
            self._size = ctypes.c_long(24)

    @property
    def kernel_checked(self) -> bool:
        """Whether files are opened with ``openat2`` (else the cached component walk)."""
        return self._how is not None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        with self._lock:
            for fd in self._dirs.values():
                if fd is not None:
                    os.close(fd)
            self._dirs.clear()
            if self._root_fd is not None:
                os.close(self._root_fd)
                self._root_fd = None

    def _refused(self, rel: str) -> FileFormatError:
        return _refused_link(self.root / rel, self.what)

    def _openat2(self, rel: str) -> int | None:
        """The fd of ``rel`` opened with openat2; None when openat2 turned out unusable here."""
        name = rel.encode()
        for _ in range(8):
            fd = self._sys(*self._args, name, self._how, self._size)
            if fd >= 0:
                return fd
            err = self._get_errno()
            if err == errno.EAGAIN:          # a rename raced the lookup (RESOLVE_BENEATH): look up again
                continue
            if err in (errno.ENOSYS, errno.EPERM, errno.EINVAL, errno.E2BIG):
                self._how = None             # no openat2 here (old kernel, seccomp): walk instead
                return None
            if err == errno.ELOOP:
                # a link at some component: the walk names the first one (or, when it has gone
                # since, the file is refused all the same)
                try:
                    os.close(open_inside(self.root, rel, self.what))
                except FileFormatError:
                    raise
                except OSError:
                    pass
                raise self._refused(rel)
            if err == errno.EXDEV:
                raise FileFormatError(f"{self.root / rel}: resolves outside {self.what} (refused)")
            if err == errno.ENXIO:
                raise FileFormatError(f"{self.root / rel}: not a regular file of {self.what} (refused)")
            raise OSError(err, os.strerror(err), str(self.root / rel))
        raise OSError(errno.EAGAIN, "the folder keeps being renamed while it is read", str(self.root / rel))

    def _dir(self, parts: tuple[str, ...]) -> int:
        """(Fallback) the fd of the directory ``parts`` below the root, from the cache or opened
        relative to its parent's fd (O_NOFOLLOW | O_DIRECTORY); called with the lock held."""
        if not parts:
            return self._root_fd
        fd = self._dirs.get(parts)
        if fd is not None:
            self._dirs.move_to_end(parts)
            return fd
        parent = self._dir(parts[:-1])
        try:
            fd = os.open(parts[-1], os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                         dir_fd=parent)
        except OSError as exc:
            here = "/".join(parts)
            if exc.errno == errno.ELOOP or (exc.errno == errno.ENOTDIR
                                            and stat.S_ISLNK(os.lstat(parts[-1], dir_fd=parent).st_mode)):
                raise self._refused(here) from None
            if exc.errno == errno.ENOTDIR:
                raise FileNotFoundError(errno.ENOENT, "a file where a folder should be", str(self.root / here)) \
                    from None
            raise
        self._dirs[parts] = fd
        while len(self._dirs) > self.max_dirs:
            os.close(self._dirs.popitem(last=False)[1])
        return fd

    def _walk(self, rel: str) -> int:
        parts = tuple(relative_parts(rel, self.root))
        with self._lock:
            if self._root_fd is None:
                raise ValueError("the folder reader is closed")
            dfd = self._dir(parts[:-1])
            try:
                return os.open(parts[-1], os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, dir_fd=dfd)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    raise self._refused(rel) from None
                if exc.errno == errno.ENXIO:
                    raise FileFormatError(f"{self.root / rel}: not a regular file of {self.what} (refused)") from None
                raise

    def open_fd(self, rel: str) -> int:
        """An fd of the file ``rel`` inside the folder, not yet checked to be a regular file
        (O_NONBLOCK); FileNotFoundError / NotADirectoryError when there is none; a link at any
        component is a :class:`FileFormatError`. ``rel`` is a plain relative name (checked)."""
        if self._how is not None:
            if not _PLAIN_NAME.match(rel) or "/./" in f"/{rel}/" or "/../" in f"/{rel}/":
                relative_parts(rel, self.root)          # (refuses a name that is not plain, naming it)
            fd = self._openat2(rel)
            if fd is not None:
                return fd
        return self._walk(rel)

    def open(self, rel: str) -> int:
        """An fd for reading the regular file ``rel`` (made blocking; a special file refused)."""
        return _checked_fd(self.open_fd(rel), self.root / rel, self.what)

    def read(self, rel: str, limit: int, too_large=None) -> bytes | None:
        """The bytes of the regular file ``rel`` (at most ``limit``, else ``too_large(message)``
        is raised, a :class:`FileFormatError` by default); None when there is no such file (or a
        directory is there)."""
        try:
            fd = self.open_fd(rel)
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            return None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                if stat.S_ISDIR(st.st_mode):
                    return None
                raise FileFormatError(f"{self.root / rel}: {file_kind(st.st_mode)}, not a regular file of "
                                      f"{self.what} (refused)")
            too_large = too_large or FileFormatError
            if st.st_size > limit:
                raise too_large(f"{self.root / rel}: {st.st_size} bytes, larger than {limit} (refused)")
            # (O_NONBLOCK stays: it does not change a read of a regular file, and the two fcntl
            # calls of making it blocking were a tenth of a small chunk's cost)
            data = read_fd_bounded(fd, st.st_size, limit)
        finally:
            os.close(fd)
        if len(data) > limit:
            raise too_large(f"{self.root / rel}: grew beyond {limit} bytes while it was read (refused)")
        return data

    def read_many(self, rels, limit: int, too_large=None) -> list:
        """``[self.read(rel, limit, too_large) for rel in rels]`` in one loop: the same checked
        open of each file (a link at any component refused, a name that is not plain refused),
        the same fstat (a regular file of at most ``limit`` bytes) and bounded read, without a
        method call and a frame per file (a store of one chunk per image reads thousands of
        files of a few KB, where that overhead was a third of a file's cost). A file that is
        anything but a regular file within its bound, or that changed size while it was read,
        is handed to :meth:`read` (opened again), which refuses or returns it exactly as for one
        file."""
        out: list = []
        append = out.append
        fstat, read, close = os.fstat, os.read, os.close
        plain, kernel = _PLAIN_NAME.match, self._how is not None
        openat2, open_fd = self._openat2, self.open_fd
        missing = (FileNotFoundError, NotADirectoryError, IsADirectoryError)
        for rel in rels:
            try:
                fd = None
                if kernel and plain(rel) and "/." not in rel and not rel.startswith("."):
                    fd = openat2(rel)       # (None: openat2 turned out unusable here; walk)
                    kernel = self._how is not None
                if fd is None:
                    fd = open_fd(rel)
            except missing:
                append(None)
                continue
            try:
                st = fstat(fd)
                size = st.st_size
                if (st.st_mode & 0o170000) == 0o100000 and size <= limit:
                    data = read(fd, size + 1)
                    if len(data) == size:
                        append(data)
                        continue
            finally:
                close(fd)
            append(self.read(rel, limit, too_large))
        return out


def read_inside(root: Path, rel: str, max_bytes: int, what: str | None = None) -> bytes:
    """The bytes of the regular file ``rel`` inside ``root`` (:func:`open_inside`), at most
    ``max_bytes`` (else :class:`FileFormatError`)."""
    path = Path(root) / rel
    with os.fdopen(open_inside(root, rel, what), "rb") as f:
        return _read_bounded(f, path, max_bytes)


def sha256_inside(root: Path, rel: str, what: str | None = None) -> str:
    """Hex SHA-256 of the regular file ``rel`` inside ``root`` (:func:`open_inside`)."""
    h = hashlib.sha256()
    with os.fdopen(open_inside(root, rel, what), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def walk_inside(root: Path, what: str | None = None, skip_hidden: bool = False) -> list[str]:
    """Every regular file below the folder ``root`` (relative names, sorted), listed without
    following any link: a symbolic link or a special file anywhere inside is refused
    (:class:`FileFormatError`), so nothing outside the folder is ever looked at."""
    root = Path(root)
    what = what or f"the folder {root}"
    out: list[str] = []
    stack = [""]
    while stack:
        rel = stack.pop()
        try:
            with os.scandir(root / rel if rel else root) as it:
                entries = sorted(it, key=lambda e: e.name)
        except NotADirectoryError:
            raise FileFormatError(f"{root / rel}: not a directory of {what} (refused)") from None
        for e in entries:
            name = f"{rel}/{e.name}" if rel else e.name
            if skip_hidden and e.name.startswith("."):
                continue
            if e.is_symlink():
                raise _refused_link(root / name, what)
            if e.is_dir(follow_symlinks=False):
                stack.append(name)
            elif e.is_file(follow_symlinks=False):
                out.append(name)
            else:
                mode = e.stat(follow_symlinks=False).st_mode
                raise FileFormatError(f"{root / name}: {file_kind(mode)}, not a regular file of {what} (refused)")
    return sorted(out)


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a regular file's bytes (read in 1 MiB blocks).

    Symbolic links, FIFOs and devices are refused with :class:`FileFormatError` (hashing a FIFO
    would block, a device would never end)."""
    h = hashlib.sha256()
    with os.fdopen(_open_regular(Path(path)), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_bounded(f, path: Path, max_bytes: int) -> bytes:
    size = os.fstat(f.fileno()).st_size
    if size > max_bytes:
        raise FileFormatError(f"{path}: larger than {max_bytes} bytes (refused)")
    data = f.read(size + 1)               # (+1: a file that grows while it is read is noticed)
    while len(data) <= max_bytes:
        more = f.read(min(1 << 20, max_bytes + 1 - len(data)))
        if not more:
            break
        data += more
    if len(data) > max_bytes:
        raise FileFormatError(f"{path}: larger than {max_bytes} bytes (refused)")
    return data


def read_regular_file(path: Path, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (else :class:`FileFormatError`).

    For files from outside (a scan folder): symlinks, FIFOs and devices are refused and no file
    can make the reader take more memory than ``max_bytes``."""
    path = Path(path)
    with os.fdopen(_open_regular(path), "rb") as f:
        return _read_bounded(f, path, max_bytes)


def read_regular_bytes(path: str, max_bytes: int) -> bytes:
    """:func:`read_regular_file` for many small files (chunks of a store): the same checks
    (a symbolic link, a FIFO, a device refused; at most ``max_bytes``) on a ``str`` path with
    plain ``os`` calls, no file object (a few microseconds a file instead of tens)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise FileFormatError(f"{path}: is a symbolic link (refused: files of a scan folder must be its own)") from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileFormatError(f"{path}: not a regular file (refused)")
        if st.st_size > max_bytes:
            raise FileFormatError(f"{path}: larger than {max_bytes} bytes (refused)")
        data = read_fd_bounded(fd, st.st_size, max_bytes)
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise FileFormatError(f"{path}: larger than {max_bytes} bytes (refused)")
    return data


def read_file_bounded(path: Path, max_bytes: int) -> bytes:
    """The bytes of a file the user names (a config: symbolic links are followed) of at most
    ``max_bytes``; a directory, a FIFO or a device is refused (:class:`FileFormatError`), and an
    OSError (missing, unreadable) propagates."""
    path = Path(path)
    st = os.stat(path)
    if stat.S_ISDIR(st.st_mode):
        raise FileFormatError(f"{path}: is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise FileFormatError(f"{path}: not a regular file")
    with open(path, "rb") as f:
        return _read_bounded(f, path, max_bytes)


def open_regular(path: Path):
    """A binary file object of a regular file (symlinks, FIFOs and devices refused)."""
    return os.fdopen(_open_regular(Path(path)), "rb")


def fsync_dir(path: Path) -> None:
    """fsync a directory, so a rename in it is durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a clean exit the file written there is fsynced
    and renamed to ``path`` (and the directory fsynced); on an exception it is removed.

    ``suffix`` is appended to the temporary name for writers that choose a format by extension."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}{suffix}")
    tmp.unlink(missing_ok=True)          # a leftover (or planted link) of that name is not written through
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS and not exc.filename:
            raise OSError(exc.errno, exc.strerror, str(path)) from None     # name the file
        raise
    fsync_dir(path.parent)


#: The steps of a directory swap (:func:`atomic_dir`), in order; :func:`_at` is called at each one
#: (a no-op: tests interrupt the swap there, tests/core/test_swap.py).
SWAP_STEPS = ("locked", "written", "old_aside", "new_in", "old_removed")


def _at(step: str) -> None:
    """A point of a directory swap where an interruption is tested (nothing happens here)."""


def swap_lock_path(path: Path) -> Path:
    """The lock beside ``path`` that every replacement of ``path`` holds while it runs; after a
    crash its record says what was being done (:func:`recover_swap` finishes it)."""
    path = Path(path)
    return path.with_name(f".{path.name}.swap")


def _remove_tree(p: Path) -> None:
    if os.path.islink(p) or (os.path.lexists(p) and not os.path.isdir(p)):
        os.unlink(p)
    elif os.path.lexists(p):
        shutil.rmtree(p)


def _finish(path: Path, record: dict) -> str | None:
    """Bring ``path`` to a consistent state after the swap ``record`` described was interrupted
    at any instant; returns what was done (None: nothing to do).

    The new tree is complete whenever the old one has been moved aside (the move comes after the
    new tree is written and fsynced), so: old aside and new there -> the new one is moved in
    (the swap is finished); new there, old still in place -> the new one (maybe incomplete) is
    removed (the swap is undone); new in place -> the old one is removed. A removal (``op`` =
    ``remove``, ``--force``) is finished."""
    parent = path.parent
    names = [record.get(k) for k in ("tmp", "old")]
    if any(n is not None and (not isinstance(n, str) or "/" in n or not n.startswith(f".{path.name}."))
           for n in names):
        return None                     # not a record this module wrote: leave everything alone
    tmp = parent / names[0] if names[0] else None
    old = parent / names[1] if names[1] else None
    done = None
    if record.get("op") == "remove":
        if old is not None and os.path.lexists(old):
            _remove_tree(old)
            done = f"finished removing the old {path.name}"
    elif record.get("op") == "swap":
        have_path = os.path.lexists(path)
        have_tmp = tmp is not None and os.path.lexists(tmp)
        have_old = old is not None and os.path.lexists(old)
        if have_tmp and have_old and not have_path:
            os.replace(tmp, path)
            fsync_dir(parent)
            _remove_tree(old)
            done = f"finished an interrupted replacement of {path.name} (the new one is in place)"
        elif have_old and not have_path:
            os.replace(old, path)
            fsync_dir(parent)
            done = f"restored {path.name} (an interrupted replacement had moved it aside)"
        else:
            if have_tmp:
                _remove_tree(tmp)
                done = f"undid an interrupted replacement of {path.name} (the old one is kept)"
            if have_old:
                _remove_tree(old)
                done = done or f"removed the old {path.name} an interrupted replacement left"
    return done


def recover_swap(path: Path) -> str | None:
    """Finish or undo an interrupted replacement of ``path`` (a killed :func:`atomic_dir` or
    :func:`remove_output`), if there is one and its process is gone; returns what was done, or
    None. Every opener of a btfrig directory calls this first, so an interruption at any instant
    of a swap is repaired by the next command. A swap in progress (its process alive) is left
    alone."""
    from btfrig.core.lock import LockedError, LockFile

    path = Path(path)
    lock_path = swap_lock_path(path)
    if not os.path.lexists(lock_path):
        return None
    try:
        lock = LockFile(lock_path, f"{path} (being replaced)").acquire()
    except LockedError:
        return None
    except OSError:
        return None                     # a read-only place: nothing can have been left half-done by us
    try:
        done = _finish(path, lock.previous) if lock.previous else None
    except BaseException:
        lock.abandon()                  # the record stays for the next opener
        raise
    lock.release()
    return done


@contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; on a clean exit it replaces ``path``; on an
    exception ``path`` is left as it was (or, if the exception came after the old tree was moved
    aside, the new one is put in place: it was complete then).

    For directory formats (``btf.zarr``): a reader never sees a half-written store, and one writer
    at a time replaces ``path`` (the swap lock beside it, :func:`swap_lock_path`, is held
    throughout: a second writer gets :class:`~btfrig.core.lock.LockedError`). A kill at any
    instant leaves either tree complete under a name the lock's record gives, and the next opener
    (:func:`recover_swap`) finishes or undoes the swap."""
    from btfrig.core.lock import LockFile

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    record = {"op": "swap", "target": path.name, "tmp": tmp.name, "old": old.name}
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = LockFile(swap_lock_path(path), f"{path} (being replaced)", record).acquire()
    consistent = False                       # (else the lock's record is left for the next opener)
    try:
        if lock.previous:
            _finish(path, lock.previous)     # a swap a killed process left half-done
        _remove_tree(tmp)
        _remove_tree(old)
        tmp.mkdir()
        try:
            _at("locked")
            yield tmp
            for dirpath, _, filenames in os.walk(tmp):
                for name in filenames:
                    _fsync_file(Path(dirpath) / name)
                fsync_dir(Path(dirpath))
            _at("written")
            if os.path.lexists(path):
                os.replace(path, old)
                _at("old_aside")
            os.replace(tmp, path)
            fsync_dir(path.parent)
            _at("new_in")
        except BaseException:
            _finish(path, record)            # as the next opener would: finished or undone
            consistent = True
            raise
        _remove_tree(old)
        consistent = True
        _at("old_removed")
    finally:
        lock.release() if consistent else lock.abandon()


def remove_output(path: Path) -> None:
    """Remove the directory ``path`` (an output ``--force`` replaces, after
    :func:`btfrig.core.outputs.claim_output` allowed it): moved aside in one rename, then deleted;
    a kill during the deletion is finished by the next opener (:func:`recover_swap`)."""
    from btfrig.core.lock import LockFile

    path = Path(path)
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    lock = LockFile(swap_lock_path(path), f"{path} (being replaced)",
                    {"op": "remove", "target": path.name, "old": old.name}).acquire()
    try:
        if lock.previous:
            _finish(path, lock.previous)
        if os.path.lexists(path):
            _remove_tree(old)
            # the folder's own lock, held across the move: a scan starting on it now is refused
            inner = LockFile(path / ".lock", f"{path} (being replaced)") if path.is_dir() else None
            if inner is not None:
                inner.acquire()
            try:
                os.replace(path, old)
            finally:
                if inner is not None:
                    inner.release()          # (moved with the folder: only its fd is closed)
            fsync_dir(path.parent)
            _at("old_aside")
            _remove_tree(old)
            _at("old_removed")
    except BaseException:
        lock.abandon()                       # the record stays: the next opener finishes the removal
        raise
    lock.release()


def parse_json(data: bytes | str, where: str | os.PathLike, allow_constants: bool = False) -> object:
    """Strict JSON from outside: NaN / Infinity, duplicate keys, deep nesting and over-long
    integers are refused with a :class:`FileFormatError` naming ``where`` and the position.
    ``allow_constants``: NaN, Infinity and -Infinity are read as floats (what Python's and
    zarr's JSON writers emit for them, e.g. a btf.zarr's unknown ``pixel_pitch_mm``)."""

    def no_constant(name):
        if allow_constants:
            return float(name)
        raise FileFormatError(f"{where}: {name} is not valid JSON (only finite numbers)")

    def no_duplicates(pairs):
        keys = [k for k, _ in pairs]
        if len(set(keys)) != len(keys):
            dup = sorted({k for k in keys if keys.count(k) > 1})
            raise FileFormatError(f"{where}: key {dup[0]!r} appears twice in one object")
        return dict(pairs)

    def bounded_int(text):
        if len(text.lstrip("-")) > MAX_JSON_INT_DIGITS:
            raise FileFormatError(f"{where}: integer of {len(text)} digits (refused)")
        return int(text)

    try:
        return json.loads(data, parse_constant=no_constant, object_pairs_hook=no_duplicates, parse_int=bounded_int)
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{where}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{where}: not UTF-8 text (byte {exc.start})") from None
    except RecursionError:
        raise FileFormatError(f"{where}: JSON nested too deeply") from None


def read_json_object(path: Path, max_bytes: int) -> dict:
    """A JSON object from a regular file of at most ``max_bytes`` (the checked open,
    :func:`read_regular_file`; strict JSON, :func:`parse_json`).

    Raises :class:`FileFormatError` naming the file for a link, a special file, an over-long
    file, bad JSON or a document that is not an object; ``FileNotFoundError`` and other
    ``OSError`` as they come."""
    doc = parse_json(read_regular_file(path, max_bytes), path)
    if not isinstance(doc, dict):
        raise FileFormatError(f"{path}: must be a JSON object, not {type(doc).__name__}")
    return doc


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_json_atomic(path: Path, doc, indent: int | None = 2) -> None:
    """Write a JSON document (strict JSON: NaN and infinity are refused) whole or not at all."""
    text = json.dumps(doc, indent=indent, allow_nan=False)
    write_bytes_atomic(path, (text + "\n").encode())


def write_exr_atomic(path: Path, rgb: np.ndarray, valid: np.ndarray | None = None) -> None:
    """OpenEXR, half float, ZIP compression, channels R, G, B (scene-linear) and ``valid``.

    Non-finite radiance and radiance beyond the half-float range are refused (a ValueError naming
    the file), not clipped: an HDR image must not silently lose its highlights."""
    import OpenEXR

    rgb32 = np.asarray(rgb, dtype=np.float32)
    if not np.all(np.isfinite(rgb32)):
        raise ValueError(f"{path}: refusing to write non-finite radiance")
    half_max = float(np.finfo(np.float16).max)
    if float(np.abs(rgb32).max(initial=0.0)) > half_max:
        raise ValueError(f"{path}: radiance {np.abs(rgb32).max():.4g} exceeds the half-float range ({half_max}); "
                         "shorten the exposures")
    channels = {"RGB": np.ascontiguousarray(rgb32.astype(np.float16))}
    if valid is not None:
        channels["valid"] = np.ascontiguousarray(np.asarray(valid, dtype=np.float16))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path, ".exr") as tmp:
        try:
            OpenEXR.File(header, channels).write(str(tmp))
        except RuntimeError as exc:
            # OpenEXR reports a failed write as RuntimeError with the C library's message; a full
            # disk, quota or file size limit becomes the OSError it is (resumable, exit 4)
            for code in NO_SPACE_ERRNOS:
                if os.strerror(code) in str(exc):
                    raise OSError(code, os.strerror(code), str(path)) from None
            raise


def read_exr(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(rgb float32 (H, W, 3), valid bool (H, W) or None) of an EXR written by
    :func:`write_exr_atomic` (or any EXR with an RGB layer).

    The header is read and checked first (one part, a data window of at most MAX_IMAGE_PIXELS,
    at most 16 channels), so a damaged or crafted file cannot make the decoder allocate an
    arbitrary amount of memory; anything unreadable is a :class:`FileFormatError`."""
    import OpenEXR

    from btfrig.core.limits import MAX_IMAGE_PIXELS

    path = Path(path)
    with open_regular(path):          # a regular file of our own (not a link, FIFO or device)
        pass
    try:
        head = OpenEXR.File(str(path), header_only=True)
        parts = len(head.parts)
        hdr = head.header()
    except Exception as exc:  # noqa: BLE001 - OpenEXR raises several types for an unreadable file
        raise FileFormatError(f"{path}: not a readable OpenEXR file ({exc})") from None
    if parts != 1:
        raise FileFormatError(f"{path}: {parts} parts, expected a single-part image")
    try:
        (x0, y0), (x1, y1) = (int(v) for v in hdr["dataWindow"][0]), (int(v) for v in hdr["dataWindow"][1])
        n_channels = len(hdr["channels"])
    except (KeyError, TypeError, ValueError) as exc:
        raise FileFormatError(f"{path}: OpenEXR header without a usable data window ({exc})") from None
    w, h = x1 - x0 + 1, y1 - y0 + 1
    if not (0 < w and 0 < h and w * h <= MAX_IMAGE_PIXELS) or n_channels > 16:
        raise FileFormatError(f"{path}: OpenEXR image of {w} x {h} px and {n_channels} channels (refused)")
    try:
        ch = OpenEXR.File(str(path)).channels()
    except Exception as exc:  # noqa: BLE001 - OpenEXR raises several types for an unreadable file
        raise FileFormatError(f"{path}: not a readable OpenEXR file ({exc})") from None
    if "RGB" not in ch:
        raise FileFormatError(f"{path}: no RGB channels (has {sorted(ch)})")
    rgb = np.asarray(ch["RGB"].pixels, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise FileFormatError(f"{path}: RGB layer has shape {rgb.shape}, expected (H, W, 3)")
    valid = None
    if "valid" in ch:
        valid = np.asarray(ch["valid"].pixels) > 0.5
        if valid.shape != rgb.shape[:2]:
            raise FileFormatError(f"{path}: valid channel has shape {valid.shape}, the image {rgb.shape[:2]}")
    return rgb, valid
