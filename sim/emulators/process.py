"""Run the DYNAMIXEL emulator in a child process, driven through a proxy.

Why: dynamixel-sdk waits for a status packet by polling the port with ``timeout=0`` in a tight
loop and gives up after ~34 ms. An emulator *thread* in the same interpreter has to win the GIL
from that loop several times per packet; on a loaded two-core machine those hand-overs can add
up to more than the SDK's timeout (measured: bursts of 4 consecutive timeouts when two test
suites ran at once). In its own process the emulator blocks in ``select`` and answers within a
millisecond, like a real servo.

The child is ``python -m sim.emulators.process`` speaking JSON lines on stdin/stdout (no
multiprocessing, so it works from any main module). The proxy forwards method calls;
:meth:`EmulatorProcess.get` evaluates an attribute path in the child (a test and simulation
hook, e.g. ``proxy.get("servos[1].table[64]")``).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        return {**dataclasses.asdict(obj), "duration": getattr(obj, "duration", None)}
    if isinstance(obj, (bytes, bytearray)):
        return list(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, dict):
        return {str(k): v for k, v in obj.items()}
    if isinstance(obj, set):
        return sorted(obj)
    raise TypeError(f"not JSON-able: {type(obj).__name__}")


class EmulatorProcess:
    """Proxy of a DYNAMIXEL emulator living in a child process; call its methods as if local."""

    def __init__(self, cfg_data: dict, **kwargs):
        self._init = {"cfg": cfg_data, "kwargs": kwargs}
        self._lock = threading.Lock()
        self._seq = 0
        self._proc: subprocess.Popen | None = None
        self.port: str | None = None

    def start(self) -> "EmulatorProcess":
        self._proc = subprocess.Popen([sys.executable, "-m", "btfrig.sim.emulators.process"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, bufsize=1)
        self._proc.stdin.write(json.dumps(self._init) + "\n")
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError("DYNAMIXEL emulator process did not start")
        _, status, value = json.loads(line)
        if status != "ok":
            raise RuntimeError(f"DYNAMIXEL emulator process: {value}")
        self.port = value
        return self

    def _call(self, name, *args, **kw):
        """One request and its reply. Requests are numbered and the child echoes the number: a
        call that an interrupt (Ctrl-C in the caller, a signal handler raising) cut short between
        its request and its reply leaves that reply in the pipe, and the next call reads past it
        instead of taking it for its own."""
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                raise RuntimeError("DYNAMIXEL emulator process is not running")
            self._seq += 1
            seq = self._seq
            self._proc.stdin.write(json.dumps([seq, name, args, kw]) + "\n")
            self._proc.stdin.flush()
            while True:
                line = self._proc.stdout.readline()
                if not line:
                    raise RuntimeError("DYNAMIXEL emulator process died")
                got, status, result = json.loads(line)
                if got == seq:
                    break
        if status != "ok":
            raise RuntimeError(f"DYNAMIXEL emulator: {result}")
        return result

    def get(self, expr: str):
        """Evaluate ``expr`` (an attribute path such as ``servos[1].table[64]``) in the child."""
        return self._call("__get__", expr)

    def angle_deg(self, dxl_id: int) -> float:
        return self._call("angle_deg", dxl_id)

    def position(self) -> dict[str, float]:
        return self._call("position")

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *a, **k: self._call(name, *a, **k)

    def stop(self) -> None:
        if self._proc is None:
            return
        if self._proc.poll() is None:
            try:
                self._call("__stop__")
            except (RuntimeError, OSError, ValueError):
                pass
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=2.0)
        for f in (self._proc.stdin, self._proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        self._proc = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def dynamixel_process(cfg, time_scale: float = 1.0, seed: int = 0, initial_deg=None,
                      model_override=None, eeprom="commissioned") -> EmulatorProcess:
    """A :class:`~sim.emulators.dynamixel.DynamixelEmulator` for ``cfg`` (ServoBusConfig) in a
    child process. ``eeprom``: ``"commissioned"`` (the config's values), ``None`` (factory) or
    ``{id: {address: (size, value)}}``."""
    if eeprom == "commissioned":
        from btfrig.sim.emulators.dynamixel import commissioned_eeprom

        eeprom = commissioned_eeprom(cfg)
    return EmulatorProcess(cfg.model_dump(), time_scale=time_scale, seed=seed,
                           initial_deg={str(k): v for k, v in (initial_deg or {}).items()},
                           model_override={str(k): v for k, v in (model_override or {}).items()},
                           eeprom={str(i): {str(a): list(v) for a, v in t.items()} for i, t in (eeprom or {}).items()})


class _Attrs(dict):
    """Names in ``get`` expressions resolve to the emulator's attributes (``emu`` is the emulator)."""

    def __init__(self, emu):
        super().__init__(emu=emu)
        self._emu = emu

    def __missing__(self, key):
        return getattr(self._emu, key)


def _main() -> None:  # the child
    from types import SimpleNamespace

    from btfrig.sim.emulators.dynamixel import DynamixelEmulator  # light imports only: no numpy, no pydantic

    out = sys.stdout

    def reply(status, value, seq=0):
        out.write(json.dumps([seq, status, value], default=_plain) + "\n")
        out.flush()

    init = json.loads(sys.stdin.readline())
    kw = init["kwargs"]
    kw["initial_deg"] = {int(k): v for k, v in kw.get("initial_deg", {}).items()}
    kw["model_override"] = {int(k): v for k, v in kw.get("model_override", {}).items()}
    kw["eeprom"] = {int(i): {int(a): tuple(v) for a, v in t.items()} for i, t in kw.get("eeprom", {}).items()}
    try:
        cfg = SimpleNamespace(servos=[SimpleNamespace(**s) for s in init["cfg"]["servos"]])
        emu = DynamixelEmulator(cfg, **kw).start()
    except Exception as exc:  # noqa: BLE001
        reply("err", f"{type(exc).__name__}: {exc}")
        return
    reply("ok", emu.port)
    for line in sys.stdin:
        seq, name, args, kwargs = json.loads(line)
        if name == "__stop__":
            reply("ok", None, seq)
            break
        try:
            if name == "__get__":
                with emu.lock:
                    result = eval(args[0], {}, _Attrs(emu))  # noqa: S307 - own test hook
            else:
                result = getattr(emu, name)(*args, **kwargs)
            reply("ok", result, seq)
        except Exception as exc:  # noqa: BLE001 - reported to the parent
            reply("err", f"{type(exc).__name__}: {exc}", seq)
    emu.stop()


if __name__ == "__main__":
    _main()
