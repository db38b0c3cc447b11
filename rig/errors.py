"""Exceptions raised by the rig drivers.

Every device error names the device, the port it is on and, where there are any, the bytes that
were sent or received, so an operator reading a journal at 3 a.m. can tell which cable to check.
"""

from __future__ import annotations

from btfrig.core.errors import DeviceFault, InputError
from btfrig.core.errors import OperatorNeeded as _OperatorNeeded


def _hex(data: bytes | bytearray | list[int] | None) -> str:
    if data is None:
        return ""
    return " ".join(f"{b:02X}" for b in bytes(data))


class DeviceError(DeviceFault):
    """A device did not do what it was asked.

    Parameters
    ----------
    device : str
        Human name of the device, e.g. ``"gantry (GRBL)"`` or ``"servo turntable (id 1)"``.
    port : str
        The serial port the device is on.
    message : str
        What went wrong.
    data : bytes, optional
        The bytes involved (a reply, a packet); shown as text and hex.
    """

    def __init__(self, device: str, port: str, message: str, data: bytes | bytearray | None = None):
        self.device = device
        self.port = port
        self.message = message
        self.data = None if data is None else bytes(data)
        text = f"{device} on {port}: {message}"
        if self.data is not None:
            text += f" [bytes {self.data!r} = {_hex(self.data) or '(none)'}]"
        super().__init__(text)


class DeviceTimeout(DeviceError):
    """A reply or an end of motion did not come in time."""


class Aborted(DeviceError):
    """A wait ended early because another device failed (a consequence, not the cause)."""


class ProtocolError(DeviceError):
    """A reply that does not parse (malformed, garbled, unexpected)."""


class DeviceDisconnected(DeviceError):
    """The port went away (cable pulled, device powered off, emulator stopped)."""


class LimitError(DeviceError):
    """A target outside the configured limits. Raised before anything is sent."""


class GrblError(DeviceError):
    """GRBL answered ``error:N``. ``code`` is N, ``meaning`` GRBL's text for it."""

    def __init__(self, device, port, code: int, meaning: str, data=None, command: str = ""):
        self.code = code
        self.meaning = meaning
        self.command = command
        super().__init__(device, port, f"command {command!r} failed: error:{code} ({meaning})", data)


class GrblAlarm(DeviceError):
    """GRBL pushed ``ALARM:N``: motion is halted and G-code is locked until ``$X`` or ``$H``.

    ``note`` says what the driver did about it (it reads on to the controller's reset banner, so
    the port is clean for the next command) and what the operator does next.
    """

    def __init__(self, device, port, code: int, meaning: str, data=None, note: str = ""):
        self.code = code
        self.meaning = meaning
        self.note = note
        super().__init__(device, port, f"ALARM:{code} ({meaning})" + (f"; {note}" if note else ""), data)


class GrblSettingsError(DeviceError):
    """The controller's ``$$`` settings differ from the rig config. ``mismatches`` lists
    ``(number, what, controller value, config value, config source)``; the message names each."""

    def __init__(self, device, port, mismatches: list[tuple[int, str, float | None, float, str]], config: str = "CFG"):
        self.mismatches = mismatches
        parts = [f"${n} ({what}) is {'missing' if have is None else f'{have:g}'} on the controller, "
                 f"{want:g} in the config ({src})" for n, what, have, want, src in mismatches]
        super().__init__(device, port, f"{len(mismatches)} firmware setting(s) differ from the rig config: "
                         + "; ".join(parts) + f". Write the config's values with `btfrig devices {config} "
                         "--apply-settings`, or correct the config", None)


class DxlCommError(DeviceError):
    """DYNAMIXEL communication failed after the bounded number of retries."""


class DxlModelError(DeviceError):
    """The servo answering the ping is not the configured model."""


class DxlStatusError(DeviceError):
    """The servo's status packet carried an error number (instruction, CRC, range, access...)."""


class DxlSettingsError(DeviceError):
    """A servo's control table differs from the rig config (operating mode, drive mode, return
    delay time, shutdown conditions, limits). ``mismatches`` as for :class:`GrblSettingsError`
    (the first element is the control-table address)."""

    def __init__(self, device, port, mismatches, config: str = "CFG"):
        self.mismatches = mismatches
        parts = [f"{what} (address {addr}) is {have} on the servo, {want} in the config ({src})"
                 for addr, what, have, want, src in mismatches]
        super().__init__(device, port, f"{len(mismatches)} control-table value(s) differ from the rig config: "
                         + "; ".join(parts) + f". Write the config's values with `btfrig devices {config} "
                         "--apply-settings`, or correct the config", None)


class DxlHardwareError(DeviceError):
    """The servo reports a Hardware Error Status (overload, overheating, ...): torque is off.

    Recovery: :meth:`rig.dynamixel.DxlServo.recover` reboots the servo (REBOOT instruction),
    which clears the status, then restores operating mode, profiles and the multi-turn offset;
    from the command line, ``btfrig devices CFG --recover``. Remove the cause (jammed sample,
    overheated motor) first.
    """

    def __init__(self, device, port, status: int, names: list[str], data=None):
        self.status = status
        self.names = names
        super().__init__(
            device, port,
            f"hardware error status 0x{status:02X} ({', '.join(names) or 'unknown bits'}); torque is off. "
            "Remove the cause, then `btfrig devices CFG --recover` (REBOOT and home again)", data)


class LightError(DeviceError):
    """The light controller reported an error (``ERR n``) or a fault (watchdog, over-temperature)."""


class UnreachableError(InputError):
    """A direction the rig cannot produce. ``reason`` says which constraint failed."""

    def __init__(self, what: str, reason: str):
        self.what = what
        self.reason = reason
        super().__init__(f"{what} is unreachable: {reason}")


class ManualSettingNeeded(_OperatorNeeded):
    """A move needs joints that a person sets by hand (``driver = "manual"``) at targets nobody
    has confirmed yet; nothing moved. ``prompts`` are the settings to ask for
    (:class:`~btfrig.rig.operator.Prompt`, kind ``"manual_joint"``): the capture engine asks them
    through its one prompt path and tries the step again; outside the engine (nobody to ask)
    this is the resumable stop of a step that needs a person (exit 7)."""

    def __init__(self, prompts: list):
        self.prompts = list(prompts)
        what = "; ".join(p.action for p in self.prompts)
        super().__init__(f"a person must set a manual joint ({what}) and confirm it; nothing moved and nothing "
                         "was guessed")
