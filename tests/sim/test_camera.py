"""The simulated camera of an emulated rig renders from the axis positions the emulators report,
through the rig's forward kinematics; positioning error and vibration are applied there, and the
true state is recorded."""

import json
import time

import numpy as np
import pytest
from btfrig.rig.config import load_rig_config
from btfrig.rig.kinematics import Kinematics, Led
from btfrig.sim.camera import SimCamera
from btfrig.sim.scene import Scene
from conftest import ROOT

from btfrig.core.directions import Direction


class FakeGrbl:
    def __init__(self, now, t_end):
        self._now, self.moves_done = now, [{"t_end": t_end}]

    def now(self):
        return self._now


class FakeEmulated:
    """The two methods (and the GRBL move log) SimCamera reads from sim.emulators.EmulatedRig."""

    def __init__(self, joints, lit, grbl=None):
        self.joints, self._lit, self.grbl, self.dynamixel = joints, lit, grbl, None

    def joint_positions(self):
        return dict(self.joints)

    def lit(self):
        return dict(self._lit)


def _scene(effects, **upd):
    return Scene.model_validate({"name": "cam", "seed": 9, "effects": effects,
                                 "camera": {"resolution": [64, 64], "focal_px": 187.0, "distance_mm": 300.0}, **upd})


def test_camera_renders_the_pose_of_the_emulated_joints(tmp_path):
    kin = Kinematics(load_rig_config(ROOT / "configs" / "sim-rig.toml"))
    pose = kin.inverse(Direction(40, 30), Direction(45, 210))
    emu = FakeEmulated(pose.joints, {(pose.led.arc, pose.led.index): 1.0})
    cam = SimCamera(_scene(["specular"]), emu, kin)
    f = cam.capture(0.02, tmp_path / "a.dng")
    v, l = kin.forward(pose.joints, pose.led)
    assert np.allclose(f.meta["true_view"], [v.theta_deg, v.phi_deg], atol=1e-6)
    assert abs(f.meta["true_view"][0] - 40) < 0.1
    assert f.meta["render_path"] == "analytic" and f.meta["vibration_blur"] is False
    # positioning error: the renderer sees joints off the reported ones, the truth records them
    (tmp_path / "raw").mkdir()
    cam_err = SimCamera(_scene(["specular", "positioning_error"], positioning={"sigma_deg": 0.3, "sigma_mm": 1.0}),
                        emu, kin)
    g = cam_err.capture(0.02, tmp_path / "raw" / "v000_l000_e0.dng")
    off = np.degrees(np.arccos(min(1.0, Direction(*g.meta["true_view"]).unit() @ v.unit())))
    assert 0.005 < off < 2.0
    rec = json.loads((tmp_path / "truth" / "captures.jsonl").read_text().splitlines()[0])
    assert rec["true_view"] == g.meta["true_view"] and set(rec["true_joints"]) == set(pose.joints)
    assert any(abs(rec["true_joints"][j] - pose.joints[j]) > 1e-4 for j in pose.joints)
    assert not np.array_equal(f.mosaic, g.mosaic)
    # fixed geometry errors: rendered (and recorded as the truth) with the rig as built, which the
    # rig's software does not know
    errs = {"rail_radius_mm": 5.0, "camera_zero_mm": 2.0, "turntable_zero_deg": 0.5, "tilt_x_deg": 0.3,
            "tilt_y_deg": -0.2, "arc_azimuth_deg": 1.0}
    built = SimCamera(_scene(["specular"], rig_errors=errs), emu, kin)
    h = built.capture(0.02, tmp_path / "b.dng")
    tv, tl = Kinematics(kin.cfg, built.scene.rig_errors.geometry(kin.cfg)).forward(pose.joints, pose.led)
    assert np.allclose(h.meta["true_view"], [tv.theta_deg, tv.phi_deg], atol=1e-6)
    assert np.allclose(h.meta["true_lights"][0][:2], [tl.theta_deg, tl.phi_deg], atol=1e-6)
    assert 0.05 < np.degrees(np.arccos(min(1.0, tv.unit() @ v.unit()))) < 2.0


def test_camera_blurs_only_an_exposure_before_the_settle_time(tmp_path):
    kin = Kinematics(load_rig_config(ROOT / "configs" / "sim-rig.toml"))
    pose = kin.inverse(Direction(0, 0), Direction(30, 0))
    lit = {(pose.led.arc, pose.led.index): 1.0}
    scene = _scene(["vibration_blur"], vibration={"amplitude_px": 3.0, "settle_s": 0.3})
    early = SimCamera(scene, FakeEmulated(pose.joints, lit, FakeGrbl(10.05, 10.0)), kin).capture(0.05, tmp_path / "e.dng")
    late = SimCamera(scene, FakeEmulated(pose.joints, lit, FakeGrbl(12.0, 10.0)), kin).capture(0.05, tmp_path / "l.dng")
    moving = SimCamera(scene, FakeEmulated(pose.joints, lit, FakeGrbl(10.0, None)), kin)
    assert moving.since_last_move() == 0.0
    assert early.meta["vibration_blur"] and early.meta["since_move_s"] == 0.05
    assert not late.meta["vibration_blur"]
    e, s = early.mosaic.astype(float), late.mosaic.astype(float)
    assert not np.array_equal(e, s) and abs(e.mean() / s.mean() - 1) < 0.01     # blurred, same light
    assert Led(pose.led.arc, pose.led.index) == pose.led


def test_compressed_waits_count_their_full_length_in_rig_time(monkeypatch):
    import btfrig.sim.emulators.base as base
    from btfrig.sim.emulators.base import CompressedWaits

    w = CompressedWaits(50.0)
    t0 = 1000.0
    # one thread's settle waits follow each other: wall 1000.000-1000.010 and 1000.015-1000.020
    w._waits.extend([(1, t0, t0 + 0.01), (1, t0 + 0.015, t0 + 0.02)])
    # 0.03 wall seconds ago: 0.015 of them inside its waits, the rest overhead at its real speed
    assert w.rig_seconds_since(0.03, now=t0 + 0.03) == pytest.approx(0.03 + 49 * 0.015)
    # an instant after the waits: only the overhead since then
    assert w.rig_seconds_since(0.005, now=t0 + 0.03) == pytest.approx(0.005)
    # a wait begun before the instant counts its remaining part (0.004 of its 0.01 wall s)
    assert w.rig_seconds_since(0.024, now=t0 + 0.03) == pytest.approx(0.024 + 49 * (0.004 + 0.005))
    # another thread's wait runs alongside, even where the compressed spans do not overlap: the
    # longer timeline decides (0.01 s of wait x 49 + the wall time), not the sum
    w._waits.append((2, t0 + 0.011, t0 + 0.021))
    assert w.rig_seconds_since(0.03, now=t0 + 0.03) == pytest.approx(0.03 + 49 * 0.015)
    slept = []
    real_sleep = time.sleep
    monkeypatch.setattr(base.time, "sleep", lambda s: (slept.append(s), real_sleep(s)))
    t = time.monotonic()
    w(0.5)                                  # 0.5 s of rig time take 0.01 s of wall time
    assert slept == [pytest.approx(0.01, rel=1e-12)]   # what it asked for (a loaded host sleeps longer)
    now = time.monotonic()                  # one instant for both ends of the interval
    assert w.rig_seconds_since(now - t, now=now) >= 0.5


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_vibration_blur_follows_the_rig_settle_time_on_the_emulated_rig(tmp_path):
    """At the demo's time scale the settle time in the rig config decides the blur: a short
    settle exposes while the camera rings, a long one does not. The rig clock here counts only
    the drivers' deliberate waits (``overhead_scale=0``), so the rig time from the move's end to
    the exposure is the settle time whatever the host's load; that software overhead counts at
    its real speed otherwise is checked on recorded instants
    (test_compressed_waits_count_their_full_length_in_rig_time)."""
    from btfrig.rig.config import rig_config_from_dict
    from btfrig.rig.hardware import DeviceRig
    from btfrig.sim.emulators import start_emulators

    scene = _scene(["vibration_blur"], vibration={"amplitude_px": 3.0, "settle_s": 0.8})
    seen = {}
    for settle in (0.05, 1.5):
        from conftest import chain_doc

        data = chain_doc(load_rig_config(ROOT / "configs" / "sim-rig.toml"))
        for j in data["joints"]:
            j["settle_s"] = settle
        cfg = rig_config_from_dict(data)
        with start_emulators(cfg, time_scale=50.0, overhead_scale=0.0) as emu:
            cam = SimCamera(scene, emu, Kinematics(emu.config))
            rig = DeviceRig(emu.config, camera=cam, settle_wait=emu.waits)
            with rig:
                rig.home()
                rig.move_to(Direction(30, 90), Direction(45, 270))
                rig.light_on(Direction(45, 270))
                f = rig.capture(0.01, tmp_path / f"s{settle}.dng")
            settles = [b - a for _, a, b in emu.waits._waits if b - a > 0.5 * settle / 50.0]
        seen[settle] = (f.meta["since_move_s"], f.meta["vibration_blur"], settles)
    short, long_ = seen[0.05], seen[1.5]
    assert short[1] and not long_[1], seen
    for settle, (since, _, settles) in seen.items():
        # the settle wait counts at its full length (within the few ms by which the driver and
        # the emulator may disagree on when the move ended) ...
        assert since == pytest.approx(settle, abs=0.1), seen
        # ... while it took 1/50 of that on the wall (recorded, not timed by the test)
        assert max(settles) == pytest.approx(settle / 50.0, rel=0.05, abs=2e-3), seen
