"""A DYNAMIXEL Protocol 2.0 bus emulator on a pty: X-series servos (XM430-W350 by default).

The official ``dynamixel_sdk`` ``PortHandler`` / ``PacketHandler`` talk to it unmodified. Packets:
header ``FF FF FD 00``, ID, little-endian length, instruction, parameters with byte stuffing
(``FF FF FD`` -> ``FF FF FD FD``), CRC-16 (polynomial 0x8005, init 0) over the stuffed packet.
Status packets use instruction 0x55 and an error byte (bit 7 = hardware alert, low bits = error
number: 1 result fail, 2 instruction, 3 CRC, 4 data range, 5 data length, 6 data limit, 7 access).

Instructions: PING, READ, WRITE, REBOOT. Control table (XM430-W350 e-Manual, addresses and
factory values): model number 0 (1020), firmware 6, ID 7, baud 8, return delay time 9 (250 =
500 us), drive mode 10 (0), operating mode 11 (3, position), homing offset 20 (0), moving threshold 24, velocity limit
44 (350), max / min position limit 48 / 52 (4095 / 0, used in position mode only), shutdown 63
(52: overheating, electrical shock, overload), torque enable 64, LED 65, hardware error status
70, profile acceleration 108, profile velocity 112, goal position 116, realtime tick 120, moving
122, present velocity 128, present position 132, present input voltage 144, present temperature
146. EEPROM (< 64) is writable only with torque off (error 7). ``eeprom`` overrides the factory
values per servo (a commissioned bus: :func:`commissioned_eeprom`).

Motion: a velocity-based trapezoidal profile from the present position to the goal with the
written profile velocity (0.229 rev/min units) and acceleration (214.577 rev/min^2 units).
The profile velocity is capped by Velocity Limit (44). A hardware error sets its bit in Hardware
Error Status (70) and the alert bit of every status packet; it drops torque only if its bit is
set in Shutdown (63) (e-Manual, Shutdown). REBOOT clears the error and turns torque off.

Position (XM430-W350 e-Manual, Present Position(132) and Homing Offset(20); the note shared by
the X series' control tables, ROBOTIS-GIT/emanual ``_includes/en/dxl/control_table_opmode_note.md``):
"Present Position(132) = Actual Position + Homing Offset(20)"; it "represents 4 byte continuous
range ... when Torque is turned off regardless of Operating Mode", and it "will be reset to an
absolute position value within one full rotation" when the mode switches to Position Control,
when torque is turned on in Position Control, and at "Turning on the power supply or using Reboot
Instruction". So at power-up and after REBOOT the count restarts at the absolute encoder's angle
in 0..4095 (plus Homing Offset), whatever turn the horn is in: the multi-turn count is lost. Goal
Position is in the same frame as Present Position (Homing Offset included). Homing Offset is
EEPROM (kept over a reboot and a power cycle; written with torque off only).

Faults: :meth:`overload` (hardware error bit 5; with the shutdown bit: torque off, motion stops),
:meth:`stall` (the horn stops: Moving stays 1), :meth:`disconnect`, and garbled / dropped /
muted status packets.
"""

from __future__ import annotations

import struct
import time
from typing import TYPE_CHECKING

from btfrig.rig.motion import Trapezoid
from btfrig.sim.emulators.base import PtyEmulator

if TYPE_CHECKING:
    from btfrig.rig.config import ServoBusConfig

PULSES_PER_REV = 4096
VEL_UNIT_PULSES_S = 0.229 / 60.0 * PULSES_PER_REV           # one profile-velocity unit in pulses/s
ACC_UNIT_PULSES_S2 = 214.577 / 3600.0 * PULSES_PER_REV      # one profile-acceleration unit in pulses/s^2

INST_PING, INST_READ, INST_WRITE, INST_REBOOT, INST_STATUS = 0x01, 0x02, 0x03, 0x08, 0x55
ERR_RESULT, ERR_INSTRUCTION, ERR_CRC, ERR_RANGE, ERR_LENGTH, ERR_LIMIT, ERR_ACCESS = 1, 2, 3, 4, 5, 6, 7
HW_OVERLOAD = 0x20

READ_ONLY = set(range(0, 7)) | {70} | set(range(120, 147 + 1))
VALID_MODES = {0, 1, 3, 4, 5, 16}


def crc16(data: bytes | bytearray) -> int:
    """DYNAMIXEL Protocol 2.0 CRC-16 (poly 0x8005, init 0, no reflection)."""
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of instruction + parameters: insert FD after every FF FF FD."""
    out = bytearray()
    for b in body:
        out.append(b)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd" and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, instruction: int, payload: bytes) -> bytes:
    """A complete Protocol 2.0 packet (status packets: payload = error byte + parameters)."""
    body = stuff(bytes([instruction]) + payload)
    head = bytes([0xFF, 0xFF, 0xFD, 0x00, dxl_id]) + struct.pack("<H", len(body) + 2)
    pkt = head + body
    return pkt + struct.pack("<H", crc16(pkt))


class ServoState:
    """One emulated servo: its control table and motion."""

    def __init__(self, dxl_id: int, model_number: int, initial_deg: float):
        self.table = bytearray(256)
        struct.pack_into("<H", self.table, 0, model_number)
        self.table[6] = 52           # firmware
        self.table[7] = dxl_id
        self.table[8] = 3            # 1 Mbps
        self.table[9] = 250          # return delay time, 2 us units
        self.table[11] = 3           # position control mode at power-up
        self.table[63] = 52          # shutdown: overheating, electrical shock, overload
        struct.pack_into("<i", self.table, 24, 10)      # moving threshold
        struct.pack_into("<i", self.table, 44, 350)     # velocity limit
        struct.pack_into("<i", self.table, 48, 4095)
        struct.pack_into("<i", self.table, 52, 0)
        struct.pack_into("<H", self.table, 144, 120)    # 12.0 V
        self.table[146] = 30
        self.pos = initial_deg / 360.0 * PULSES_PER_REV  # continuous, pulses (multi-turn truth)
        self.turns_offset = 0.0      # present = pos - turns_offset + homing offset
        self.restart_count()         # power-up: the count starts within one turn
        self.seg = None              # (start, goal, profile, t0)
        self.stalled = False
        self.booting_until = -1.0
        self.moves: list[dict] = []
        #: (emulated time, address, length, Moving) of the latest READs: when the driver polled,
        #: on the emulated clock (a test counts the polls after a move's end, whatever the load)
        self.reads: list[tuple[float, int, int, int]] = []

    @property
    def id(self) -> int:
        return self.table[7]

    def restart_count(self) -> None:
        """Power-up / REBOOT: Present Position restarts at the absolute angle within one turn
        (0..4095) plus Homing Offset (e-Manual, Present Position note)."""
        self.turns_offset = self.pos - (self.pos % PULSES_PER_REV)

    @property
    def homing_offset(self) -> int:
        return self.u32(20)

    def u32(self, addr):
        return struct.unpack_from("<i", self.table, addr)[0]


def commissioned_eeprom(cfg: ServoBusConfig) -> dict[int, dict[int, tuple[int, int]]]:
    """Per servo id, the EEPROM values ``{address: (size, value)}`` of a bus set up for ``cfg``
    (what ``--apply-settings`` writes: :func:`rig.dynamixel.expected_control_table`)."""
    from btfrig.rig.dynamixel import expected_control_table

    factory = ServoState(0, 0, 0.0)
    out = {}
    for spec in cfg.servos:
        vals = {}
        for c in expected_control_table(spec):
            have = int.from_bytes(factory.table[c.addr:c.addr + c.size], "little")
            vals[c.addr] = (c.size, c.value_to_write(have) if not c.matches(have) else have)
        out[spec.id] = vals
    return out


class DynamixelEmulator(PtyEmulator):
    """Servos of a :class:`~rig.config.ServoBusConfig` on one emulated bus.

    ``initial_deg`` maps servo id to its power-up angle (default: 0 for all).
    """

    boot_time_s = 0.3
    packet_timeout_s = 0.01

    def __init__(self, cfg: ServoBusConfig, time_scale: float = 1.0, seed: int = 0,
                 initial_deg: dict[int, float] | None = None, model_override: dict[int, int] | None = None,
                 eeprom: dict[int, dict[int, tuple[int, int]]] | None = None):
        super().__init__("dynamixel", time_scale, seed)
        self.cfg = cfg
        initial_deg = initial_deg or {}
        model_override = model_override or {}
        self.servos = {s.id: ServoState(s.id, model_override.get(s.id, s.model_number), initial_deg.get(s.id, 0.0))
                       for s in cfg.servos}
        for dxl_id, values in (eeprom or {}).items():
            for addr, (size, value) in values.items():
                self.servos[int(dxl_id)].table[int(addr):int(addr) + size] = int(value).to_bytes(size, "little", signed=value < 0)
        self.joint_of = {s.id: s.joint for s in cfg.servos}
        self._buf = bytearray()
        self._last_rx = 0.0
        self.packets_in = 0
        self.crc_errors = 0

    # ---------------------------------------------------------------- api for tests and the sim camera
    def angle_deg(self, dxl_id: int) -> float:
        """True mechanical angle of a servo (continuous, degrees)."""
        with self.lock:
            s = self.servos[dxl_id]
            self._advance(s)
            return s.pos * 360.0 / PULSES_PER_REV

    def position(self) -> dict[str, float]:
        """True angle of every servo by joint name (degrees)."""
        return {self.joint_of[i]: self.angle_deg(i) for i in self.servos}

    def overload(self, dxl_id: int) -> None:
        """Overload hardware error: alert bit set; with the overload bit in Shutdown (63, set at
        the factory) torque goes off and motion stops where it is."""
        with self.lock:
            s = self.servos[dxl_id]
            self._advance(s)
            s.table[70] |= HW_OVERLOAD
            if s.table[63] & HW_OVERLOAD:
                s.seg = None
                s.table[64] = 0

    def stall(self, dxl_id: int, stalled: bool = True) -> None:
        """The horn is blocked: position stops advancing, Moving stays 1."""
        with self.lock:
            s = self.servos[dxl_id]
            self._advance(s)
            s.stalled = stalled

    # ---------------------------------------------------------------- motion
    def _advance(self, s: ServoState) -> None:
        if s.seg is None or s.stalled:
            return  # a stalled horn stays where it is (Moving stays 1)
        start, goal, prof, t0 = s.seg
        t = self.now() - t0
        sign = 1.0 if goal >= start else -1.0
        s.pos = start + sign * prof.position(t)
        if t >= prof.duration:
            s.pos = float(goal)
            s.moves[-1]["t_end"] = t0 + prof.duration
            s.seg = None

    def _moving(self, s: ServoState) -> int:
        self._advance(s)
        return 1 if s.seg is not None else 0

    def _present(self, s: ServoState) -> int:
        self._advance(s)
        return int(round(s.pos - s.turns_offset)) + s.homing_offset

    def _start_move(self, s: ServoState) -> None:
        self._advance(s)
        goal = s.u32(116) - s.homing_offset + s.turns_offset      # Goal Position: Present Position's frame
        vel = min(s.u32(112) or 1 << 30, s.u32(44)) * VEL_UNIT_PULSES_S or 1e6
        acc = s.u32(108) * ACC_UNIT_PULSES_S2 or 1e7
        prof = Trapezoid(abs(goal - s.pos), vel, acc)
        t0 = self.now()
        s.seg = (s.pos, goal, prof, t0)
        s.moves.append({"goal": goal, "t_start": t0, "t_end": None, "profile": prof})

    # ---------------------------------------------------------------- protocol
    def on_bytes(self, data: bytes) -> None:
        now = time.monotonic()
        if self._buf and now - self._last_rx > self.packet_timeout_s:
            self._buf.clear()            # stale partial packet: the new bytes start afresh
        self._buf += data
        self._last_rx = now
        while True:
            i = self._buf.find(b"\xff\xff\xfd\x00")
            if i < 0:
                del self._buf[:-3]
                return
            del self._buf[:i]
            if len(self._buf) < 7:
                return
            length = struct.unpack_from("<H", self._buf, 5)[0]
            total = 7 + length
            if total > 1024:
                del self._buf[:4]
                continue
            if len(self._buf) < total:
                return
            pkt = bytes(self._buf[:total])
            del self._buf[:total]
            self.packets_in += 1
            self._handle(pkt)

    def _status(self, s: ServoState, err: int, params: bytes = b"") -> None:
        if s.table[70]:
            err |= 0x80
        self.send(build_packet(s.id, INST_STATUS, bytes([err]) + params), "status")

    def _handle(self, pkt: bytes) -> None:
        dxl_id, inst = pkt[4], pkt[7]
        s = self.servos.get(dxl_id)
        if s is None or self.now() < s.booting_until:
            return  # nobody answers
        if crc16(pkt[:-2]) != struct.unpack_from("<H", pkt, len(pkt) - 2)[0]:
            self.crc_errors += 1
            return self._status(s, ERR_CRC)
        params = unstuff(pkt[8:-2])
        if inst == INST_PING:
            return self._status(s, 0, bytes(s.table[0:2]) + bytes([s.table[6]]))
        if inst == INST_READ:
            if len(params) != 4:
                return self._status(s, ERR_LENGTH)
            addr, n = struct.unpack("<HH", params)
            if addr + n > 256:
                return self._status(s, ERR_ACCESS)
            self._refresh(s)
            s.reads.append((self.now(), addr, n, s.table[122]))
            if len(s.reads) > 2000:
                del s.reads[:1000]
            return self._status(s, 0, bytes(s.table[addr:addr + n]))
        if inst == INST_WRITE:
            if len(params) < 3:
                return self._status(s, ERR_LENGTH)
            addr = struct.unpack_from("<H", params, 0)[0]
            data = params[2:]
            return self._status(s, self._write(s, addr, data))
        if inst == INST_REBOOT:
            self._status(s, 0)
            self._reboot(s)
            return
        return self._status(s, ERR_INSTRUCTION)

    def _refresh(self, s: ServoState) -> None:
        struct.pack_into("<i", s.table, 132, self._present(s))
        s.table[122] = self._moving(s)
        struct.pack_into("<H", s.table, 120, int(self.now() * 1000) % 32768)
        v = 0.0
        if s.seg is not None:
            start, goal, prof, t0 = s.seg
            v = prof.velocity(self.now() - t0) * (1 if goal >= start else -1) / VEL_UNIT_PULSES_S
        struct.pack_into("<i", s.table, 128, int(v))

    def _write(self, s: ServoState, addr: int, data: bytes) -> int:
        end = addr + len(data)
        if end > 256 or any(a in READ_ONLY for a in range(addr, end)):
            return ERR_ACCESS
        if addr < 64 and s.table[64]:
            return ERR_ACCESS                       # EEPROM locked while torque is on
        if addr <= 11 < end and data[11 - addr] not in VALID_MODES:
            return ERR_RANGE
        if addr <= 64 < end and data[64 - addr] not in (0, 1):
            return ERR_RANGE
        if addr <= 64 < end and data[64 - addr] == 1 and s.table[70]:
            return ERR_RESULT                       # no torque while a hardware error is latched
        if addr == 116 and len(data) == 4:
            goal = struct.unpack("<i", data)[0]
            if s.table[11] == 4:
                if abs(goal) > 1048575:
                    return ERR_LIMIT
            elif s.table[11] == 3:
                if not s.u32(52) <= goal <= s.u32(48):
                    return ERR_LIMIT
        mode_before = s.table[11]
        torque_before = s.table[64]
        s.table[addr:end] = data
        if addr <= 11 < end and s.table[11] == 3 and mode_before != 3:
            self._advance(s)
            s.restart_count()                       # switched to Position Control: within one turn
        if addr <= 64 < end and s.table[64] == 1 and not torque_before and s.table[11] == 3:
            self._advance(s)
            s.restart_count()                       # torque on in Position Control: within one turn
        if addr <= 64 < end and s.table[64] == 0:
            self._advance(s)
            s.seg = None                            # torque off: the horn stops
        if addr <= 116 < end and s.table[64]:
            self._start_move(s)
        return 0

    def _reboot(self, s: ServoState) -> None:
        self._advance(s)
        s.seg = None
        s.table[64] = 0
        s.table[70] = 0
        struct.pack_into("<i", s.table, 108, 0)          # RAM back to its initial values
        struct.pack_into("<i", s.table, 112, 0)
        # the multi-turn count is lost: Present Position restarts within one turn (+ Homing Offset)
        s.restart_count()
        struct.pack_into("<i", s.table, 116, self._present(s))
        s.booting_until = self.now() + self.boot_time_s

    def on_tick(self) -> None:
        for s in self.servos.values():
            self._advance(s)
        # like the firmware's packet timeout: an incomplete packet (e.g. a corrupted length
        # field) is dropped after a silence, so one bad packet cannot swallow the next ones
        if self._buf and time.monotonic() - self._last_rx > self.packet_timeout_s:
            self._buf.clear()
