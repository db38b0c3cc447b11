"""The dome topology: config, kinematics (each direction a device index) and the dome rig's
flashes on the light controller (driver talking to the emulator on a pty)."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.core.config import ConfigError
from btfrig.core.directions import Direction, bonn_dome1
from btfrig.core.resources import config_path
from btfrig.rig.config import load_rig_config, rig_config_from_dict
from btfrig.rig.dome import DomeKinematics, DomeRig, flash_leds, leds_per_ring
from btfrig.rig.errors import UnreachableError
from btfrig.rig.kinematics import Led


@pytest.fixture(scope="module")
def dome_cfg():
    return load_rig_config(config_path("dome-rig.toml"))


def test_dome_config_and_flash_leds(dome_cfg):
    kin = DomeKinematics(dome_cfg)
    assert len(kin.cameras) == len(kin.flashes) == 151
    assert leds_per_ring(kin.flashes) == [1, 6, 12, 12, 12, 18, 18, 24, 24, 24]
    assert len(set(kin.leds)) == 151
    # ring 6 (52.5 deg, offset 7.5): LED k at azimuth 7.5 + 20 k
    ring6 = [(f, led) for f, led in zip(kin.flashes, kin.leds) if led.arc == 6]
    assert [led.index for f, led in sorted(ring6, key=lambda x: x[0].phi_deg)] == list(range(18))
    assert {f.phi_deg for f, led in ring6 if led.index == 2} == {47.5}
    for i, led in enumerate(kin.leds):
        assert kin.flash_of_led(led) == i
    with pytest.raises(ValueError, match=r"LED \(arc 0, index 1\) is not a flash"):
        kin.flash_of_led(Led(0, 1))
    assert flash_leds([Direction(30, 90), Direction(30, 0), Direction(10, 5)]) == [Led(1, 1), Led(1, 0), Led(0, 0)]


def base(**kin):
    return {"name": "d", "kinematics": {"topology": "dome", **kin}, "light_controller": {"port": "sim"}}


def test_dome_config_errors():
    with pytest.raises(ConfigError, match=r"needs a \[kinematics.dome\] section"):
        rig_config_from_dict(base())
    with pytest.raises(ConfigError, match=r"a dome's lights are its flashes"):
        rig_config_from_dict(base(dome={}, arcs=[{"index": 0, "elevations_deg": [10.0]}]))
    with pytest.raises(ConfigError, match=r"kinematics.dome is only for topology 'dome'"):
        rig_config_from_dict({"name": "x", "kinematics": {"topology": "yale03", "dome": {},
                                                          "arcs": [{"index": 0, "elevations_deg": [0.0]}]},
                              "light_controller": {"port": "sim"}})
    many = [[float(t), 0.0] for t in range(0, 85, 5)]       # 17 elevation rings > 16 arcs
    with pytest.raises(ConfigError, match=r"17 elevation rings; the light controller has 16 arcs"):
        rig_config_from_dict(base(dome={"flashes": {"sampling": "list", "directions_deg": many}}))
    with pytest.raises(ConfigError, match=r"a direction is listed twice"):
        rig_config_from_dict(base(dome={"cameras": {"sampling": "list", "directions_deg": [[10, 0], [10, 360]]}}))
    with pytest.raises(ConfigError, match=r"not used by topology 'dome'"):
        rig_config_from_dict({**base(dome={}), "servos": {"port": "sim", "servos": [
            {"joint": "turntable", "id": 1, "min": -10, "max": 10, "max_velocity": 1, "acceleration": 1}]}})


def test_each_direction_is_a_device_index(dome_cfg):
    kin = DomeKinematics(dome_cfg)
    dirs = bonn_dome1()
    for i in (0, 1, 17, 75, 150):
        pose = kin.inverse(dirs[i], dirs[(i * 7) % 151])
        assert pose.camera == i and pose.flash == (i * 7) % 151
        assert pose.led == kin.leds[pose.flash]
        assert pose.view_error_deg < 1e-6 and kin.forward(pose.camera, pose.flash) == (dirs[i], dirs[(i * 7) % 151])
    # the same direction for camera and flash: the flash sits by its camera's lens
    assert kin.inverse(dirs[40], dirs[40]).camera == 40
    # a hair off is still that camera (the azimuth of the pole is irrelevant)
    assert kin.inverse(Direction(0.2, 123.0), Direction(11.1, 15.2)).camera == 0
    with pytest.raises(UnreachableError, match=r"nearest camera 0 is 5.00 deg off > view tolerance 0.5") as exc:
        kin.inverse(Direction(5.0, 0.0), dirs[3])
    assert "flash" not in exc.value.reason
    with pytest.raises(UnreachableError, match=r"nearest flash \d+ is .* deg off > light tolerance"):
        kin.inverse(dirs[3], Direction(85.0, 0.0))


class FakeCameras:
    """Records which LEDs the emulator had on at every capture; can be told to fail."""

    def __init__(self, emulated, fail_at: int | None = None):
        self.emulated, self.fail_at = emulated, fail_at
        self.exposure = None
        self.shots: list[tuple[dict, list[int], float]] = []

    def connect(self):
        return "fake"

    def set_exposure(self, t):
        self.exposure = t

    def capture(self, cameras, exposure_s, paths):
        if self.fail_at is not None and len(self.shots) == self.fail_at:
            raise RuntimeError("camera 3 stopped answering")
        self.shots.append((dict(self.emulated.lit()), list(cameras), exposure_s))
        return {c: None for c in cameras}

    def close(self):
        pass


class Clock:
    def __init__(self):
        self.t = 100.0
        self.slept: list[float] = []

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.slept.append(s)
        self.t += s


def test_dome_rig_fires_the_right_flash_waits_for_recycling_and_ends_dark(dome_cfg):
    from btfrig.sim.emulators import start_emulators

    clock = Clock()
    with start_emulators(dome_cfg) as emu:
        assert emu.lights.leds_per_arc == [1, 6, 12, 12, 12, 18, 18, 24, 24, 24]
        cams = FakeCameras(emu)
        rig = DomeRig(emu.config, cams, time_scale=10.0, sleep=clock.sleep, clock=clock)
        try:
            rig.connect()
            rig.home()
            with pytest.raises(RuntimeError, match="set_exposure before the first shot"):
                rig.fire(0, {0: None})
            rig.set_exposure(0.02)
            assert clock.slept == [0.05]                     # exposure change 0.5 s / time scale 10
            rig.fire(75, {3: None, 9: None})
            rig.fire(76, {3: None})                          # another flash: no wait
            assert clock.slept == [0.05]
            clock.t += 0.1
            rig.fire(75, {4: None})                          # flash 75 again: 3.0 s / 10 recycle from its firing
            assert clock.slept[-1] == pytest.approx(0.3 - 0.1)
            lit = [s[0] for s in cams.shots]
            led = {f: (rig.kin.leds[f].arc, rig.kin.leds[f].index) for f in (75, 76)}
            assert lit == [{led[75]: 1.0}, {led[76]: 1.0}, {led[75]: 1.0}]
            assert [s[1] for s in cams.shots] == [[3, 9], [3], [4]] and cams.shots[0][2] == 0.02
            assert emu.lit() == {}                           # off between shots
            assert rig.stats["shots"] == 3 and rig.stats["recycle_wait_s"] == pytest.approx(2.0)
            cams.fail_at = 3
            with pytest.raises(RuntimeError, match="camera 3 stopped answering"):
                rig.fire(10, {1: None})
            assert emu.lit() == {}                           # made safe: every flash off
        finally:
            rig.close()


def test_dome_rig_refuses_a_controller_with_other_rings(dome_cfg):
    from btfrig.sim.emulators import start_emulators

    small = rig_config_from_dict(base(dome={"flashes": {"sampling": "list", "directions_deg": [[10, 0], [20, 0]]},
                                            "cameras": {"sampling": "list", "directions_deg": [[0, 0]]}}))
    with start_emulators(small) as emu:
        cfg = dome_cfg.model_copy(update={"light_controller": emu.config.light_controller})
        rig = DomeRig(cfg, FakeCameras(emu))
        with pytest.raises(ValueError, match=r"has LEDs \[1, 1\] per arc; this dome's flash rings need \[1, 6,"):
            rig.connect()
        rig.close()
    assert np.all(np.isfinite(DomeKinematics(small)._cam_vec))
