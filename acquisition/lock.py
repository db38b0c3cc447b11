"""Lock files: one scan per rig, one writer per scan folder.

A lock is a file created exclusively (O_CREAT | O_EXCL) holding the owner's pid, host and start
time. A lock whose owner is gone (same host, pid no longer alive) is stale: it is reported and
taken over. A live owner's lock makes the new scan refuse to start.

The rig lock lives in ``$BTFRIG_LOCK_DIR`` (default ``/tmp/btfrig-locks``), named after the rig's
device ports, so two configs that name the same serial ports still exclude each other.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from pathlib import Path

from btfrig.core.errors import Busy
from btfrig.core.io import FileFormatError, parse_json, read_regular_file


class LockedError(Busy):
    """Another live process holds the lock."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class LockFile:
    def __init__(self, path: Path, what: str):
        self.path = Path(path)
        self.what = what
        self.stale_report: str | None = None
        self.held = False

    def acquire(self) -> "LockFile":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "what": self.what}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                owner = self._read()
                pid = int(owner.get("pid", -1))
                if owner.get("host") == me["host"] and pid > 0 and not _alive(pid):
                    self.stale_report = (f"stale lock {self.path} from pid {pid} (started {owner.get('started')}) "
                                         "whose process is gone: taken over")
                    self.path.unlink(missing_ok=True)
                    continue
                if not owner:
                    raise LockedError(f"{self.what}: lock {self.path} exists but is unreadable; "
                                      "remove it if no scan is running")
                raise LockedError(f"{self.what} is in use by pid {owner.get('pid')} on {owner.get('host')} "
                                  f"since {owner.get('started')} (lock {self.path})")
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
                f.flush()
                os.fsync(f.fileno())
            self.held = True
            return self
        raise LockedError(f"{self.what}: could not take lock {self.path}")

    def _read(self) -> dict:
        """The lock's owner record ({} when it cannot be read: not a regular file, not JSON)."""
        try:
            doc = parse_json(read_regular_file(self.path, 64 * 1024), self.path)
        except (OSError, FileFormatError):
            return {}
        if not isinstance(doc, dict):
            return {}
        pid = doc.get("pid")
        return doc if isinstance(pid, int) and not isinstance(pid, bool) else {**doc, "pid": -1}

    def release(self) -> None:
        if self.held:
            if self._read().get("pid") == os.getpid():
                self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def rig_lock_path(ports: list[str]) -> Path:
    base = Path(os.environ.get("BTFRIG_LOCK_DIR", "/tmp/btfrig-locks"))
    key = hashlib.sha256("\n".join(sorted(ports)).encode()).hexdigest()[:16]
    return base / f"rig-{key}.lock"
