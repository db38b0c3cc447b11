"""One rig session and one make-safe guard.

:func:`rig_session` is the one way btfrig drives hardware: it opens the rig (``open_rig()``, a
context manager the workflow passes in: a device rig whose ``"sim"`` ports it serves with the
device emulators, the in-process simulated rig, a dome; so this layer never imports the
simulator), connects, homes, yields the rig, and on *any* way out of the block (a return, an
exception in ``connect``, in ``home`` or in the block, KeyboardInterrupt, SystemExit) makes it
safe (lights off, motion stopped) and closes it, then leaves what ``open_rig()`` opened
(emulators stopped). The scan, the calibration captures, ``btfrig devices``, the trade-off study
and the library all open their rigs here.

:class:`SafetyGuard` is the one make-safe guard of the drivers' rigs (:class:`rig.hardware.DeviceRig`,
:class:`rig.dome.DomeRig`): every call that moves or switches a light goes through
:meth:`SafetyGuard._guard`, which makes the rig safe on any exception before it propagates, and
:meth:`SafetyGuard.make_safe` reaches every device (a fault on one does not keep the next from
its safe command) and never raises.
"""

from __future__ import annotations

from contextlib import ExitStack, contextmanager
from typing import Callable, ContextManager, Iterator

from btfrig.rig.errors import ManualSettingNeeded


class SafetyGuard:
    """The make-safe guard. A rig lists its devices' safe commands in :meth:`_safe_actions`
    (lights off first: the light controller's own watchdog is the last line of defence, not the
    first); :meth:`make_safe` runs every one of them; :meth:`_guard` wraps a call."""

    def _safe_actions(self) -> list[Callable[[], None]]:
        raise NotImplementedError

    def _before_safe(self) -> None:
        """State forgotten before the safe commands (what the joints hold is read again)."""

    def make_safe(self) -> None:
        """Every device's safe command, each tried whatever the others did. Idempotent; never raises."""
        self._before_safe()
        for action in self._safe_actions():
            try:
                action()
            except Exception:  # noqa: BLE001 - make_safe must reach every device
                pass

    def _guard(self, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``; on any exception (KeyboardInterrupt included) the rig is made
        safe before the exception propagates."""
        try:
            return fn(*args, **kwargs)
        except ManualSettingNeeded:
            raise                 # raised before anything moved: the rig holds where it stands
        except BaseException:
            self.make_safe()
            raise


def _quietly(fn) -> BaseException | None:
    try:
        fn()
    except Exception as exc:  # noqa: BLE001 - reported by the caller (or hidden by the error in flight)
        return exc
    return None


@contextmanager
def rig_session(open_rig: Callable[[], ContextManager], *, connect: bool = True, home: bool = True,
                connect_kwargs: dict | None = None, on_phase: Callable[[str], None] | None = None) -> Iterator:
    """A connected, homed rig for the block; made safe and closed on every way out.

    Parameters
    ----------
    open_rig : callable
        Returns a context manager that yields the rig (a :class:`~btfrig.rig.base.RigBackend`,
        or a dome rig) and, on exit, releases what it set up (emulators, ports).
    connect, home : bool
        Whether the session connects (with ``connect_kwargs``) and homes the rig before the block.
    on_phase : callable, optional
        Told ``"homing"`` before the rig homes (a capture's log: ``btfrig status`` says so).

    Yields
    ------
    rig
        The rig, connected and homed as asked.

    Notes
    -----
    The rig is made safe (``make_safe``) and closed (``close``) whatever ends the block, and
    whatever ends ``connect`` or ``home``: an exception, KeyboardInterrupt or SystemExit is
    re-raised afterwards unchanged. A failure to close while an exception is in flight does not
    replace that exception; after a clean block it is raised.
    """
    with ExitStack() as stack:
        rig = stack.enter_context(open_rig())
        try:
            if connect:
                rig.connect(**(connect_kwargs or {}))
            if home:
                if on_phase is not None:
                    on_phase("homing")
                rig.home()
            yield rig
        except BaseException:
            _quietly(rig.make_safe)
            _quietly(rig.close)
            raise
        else:
            _quietly(rig.make_safe)
            rig.close()


@contextmanager
def opened(rig) -> Iterator:
    """``open_rig`` for a rig object that needs nothing set up around it."""
    yield rig
