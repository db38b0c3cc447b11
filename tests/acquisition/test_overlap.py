"""Capture overlapped with motion on the emulated rig: a fault in the worker's half of a step
(transfer, merge, write) leaves that step's files absent or unjournaled, never journaled and
half-written; the journal stays in order; and the time model matches what the executor does."""

import time

import numpy as np
import pytest
from btfrig.acquisition.executor import StepFailed, run_steps
from conftest import SIM_SCENE, merged, rings, schedule_doc, sim_job

from btfrig import scanning
from btfrig.formats.scan import ScanFolder
from btfrig.job import load_job

SCENE = merged(SIM_SCENE, name="overlap-test", effects=["sensor_noise"], camera={"focal_px": 600.0},
               sample={"material": {"diffuse": {"base": [0.6, 0.5, 0.4], "alt": [0.2, 0.3, 0.5], "scale_mm": 8.0}}})
SCHEDULE = schedule_doc("overlap-2x3", rings([30.0], [2]), rings([15.0, 60.0], [1, 2], 45.0))


def make_job(tmp_path, time_scale=100.0, timing: dict | None = None):
    return load_job(sim_job(tmp_path, scene=SCENE, schedule=SCHEDULE, timing=timing,
                            executor={"retries": 1, "backoff_s": 0.01, "min_free_mb": 1, "time_scale": time_scale,
                                      "plan_budget_s": 0.2}))


class FetchFault:
    """Wraps a rig: the fetch of exposure number ``at`` (in the worker) raises, ``times`` times."""

    def __init__(self, rig, at: int, times: int = 1):
        self.rig, self.at, self.left, self.n = rig, at, times, 0

    def __getattr__(self, name):
        return getattr(self.rig, name)

    def expose(self, exposure_s, path):
        pending = self.rig.expose(exposure_s, path)
        self.n += 1
        if self.n == self.at and self.left > 0:
            self.left -= 1
            return _Broken()
        return pending


class _Broken:
    def fetch(self):
        from btfrig.rig.errors import DeviceTimeout

        raise DeviceTimeout("camera", "sim", "USB transfer stalled")


def _consistent(folder: ScanFolder) -> dict:
    st = folder.read_journal()
    assert not st.torn_tail and not st.bad_lines
    for rec in st.records.values():
        assert not folder.verify_record(rec), rec.step
    return st.records


@pytest.mark.parametrize("retries", [0, 1])
def test_fault_in_the_worker_half_of_a_step(tmp_path, retries):
    job = make_job(tmp_path)
    folder = scanning.create_scan_from_job(tmp_path / "s", job, oracle=True)
    steps, sch = scanning.steps_of(folder)
    joints = folder.manifest().joints
    bad_step = steps[2]                      # its first exposure is the 5th
    with scanning.open_rig(folder) as rig:
        rig.connect()
        rig.home()
        wrapped = FetchFault(rig, at=5)
        if retries:
            s = run_steps(wrapped, folder, steps, list(sch.exposure.bracket_s), retries=1, backoff_s=0.0,
                          sleep=lambda s: None, joints=joints)
            assert s.steps_captured == len(steps)
        else:
            with pytest.raises(StepFailed, match="USB transfer stalled"):
                run_steps(wrapped, folder, steps, list(sch.exposure.bracket_s), retries=0, joints=joints)
            assert rig.camera.emulated.lit() == {}
        rig.close()
    recs = _consistent(folder)
    order = [int(line.split('"step":')[1].split(",")[0]) for line in folder.journal_path.read_text().splitlines()]
    planned = [s.index for s in steps]
    if retries:
        assert order == planned                              # in order, the failed step retried in place
    else:
        assert order == planned[:2]                          # everything before the fault, nothing after
        assert bad_step.index not in recs
        assert not list(folder.root.rglob(".*.tmp-*"))
    log = folder.log_path.read_text()
    assert log.count('"event":"step_failed"') == 1


def test_fault_while_moving_keeps_the_worker_step(tmp_path):
    """A move fails while the worker holds the previous step: that step is journaled (its files
    are whole), the failing step is retried."""
    job = make_job(tmp_path)
    folder = scanning.create_scan_from_job(tmp_path / "s", job, oracle=True)
    steps, sch = scanning.steps_of(folder)
    joints = folder.manifest().joints
    with scanning.open_rig(folder) as rig:
        rig.connect()
        rig.home()
        calls = {"n": 0}
        real = rig.move_joints

        def flaky_move(t):
            calls["n"] += 1
            if calls["n"] == 3:
                from btfrig.rig.errors import DeviceTimeout

                raise DeviceTimeout("servos", "sim", "no status")
            return real(t)

        rig.move_joints = flaky_move
        s = run_steps(rig, folder, steps, list(sch.exposure.bracket_s), retries=1, backoff_s=0.0,
                      sleep=lambda s: None, joints=joints)
        rig.close()
    assert s.steps_captured == len(steps)
    recs = _consistent(folder)
    assert sorted(recs) == sorted(s_.index for s_ in steps)


def test_the_camera_is_free_once_the_frames_are_transferred(tmp_path):
    """The worker marks the camera free after every frame's transfer, before any decoding (the
    next step's exposures need not wait for the host's work); a frame without a separate
    transfer is fetched whole first."""
    import threading

    from btfrig.acquisition.executor import finish_step
    from btfrig.acquisition.schedule import Step
    from btfrig.core.directions import Direction
    from btfrig.rig.base import ReadyFrame

    events = []
    free = threading.Event()

    class Buffered:
        def __init__(self, k, frame):
            self.k, self.frame = k, frame

        def transfer(self):
            events.append(("transfer", self.k, free.is_set()))

        def fetch(self):
            events.append(("decode", self.k, free.is_set()))
            return self.frame

    job = make_job(tmp_path)
    folder = scanning.create_scan_from_job(tmp_path / "s", job, oracle=True)
    frames = []
    with scanning.open_rig(folder) as rig:
        rig.connect()
        for k, t in enumerate((0.02, 0.08)):
            frames.append(rig.camera.capture(t, folder.raw_path(0, 0, k)))
        rig.close()
    step = Step(0, 0, 0, Direction(30.0, 0.0), Direction(15.0, 45.0))
    front = {"step": step, "axes": {}, "actual": None, "files": [folder.raw_path(0, 0, k) for k in range(2)],
             "pending": [(0.02, Buffered(0, frames[0])), (0.08, ReadyFrame(frames[1]))], "notes": [],
             "exposures": None, "t_start": 0.0, "t_exposed": 0.0}
    rec = finish_step(folder, front, camera_free=free)
    assert events == [("transfer", 0, False), ("decode", 0, True)]
    assert rec["exposures_s"] == [0.02, 0.08] and 0 < rec["valid_fraction"] <= 1


def _move_spans(emu, rig_cfg) -> list[tuple[float, float]]:
    """Every move the emulators ran, as (start, end) on the host's monotonic clock: the instants
    each emulator logged on its own emulated clock (a move's start, plus its trapezoid's
    duration), mapped through that clock's origin and time scale (CLOCK_MONOTONIC is one clock for
    the emulator processes and this one)."""
    spans = []
    g = emu.grbl
    if g is not None:
        spans += [(g.clock.t0 + m["t_start"] / g.time_scale, g.clock.t0 + (m["t_start"] + m["profile"].duration) / g.time_scale)
                  for m in g.moves_done]
    if emu.dynamixel is not None:
        t0, scale = emu.dynamixel.get("clock.t0"), emu.dynamixel.get("time_scale")
        for s in rig_cfg.servos.servos:
            spans += [(t0 + m["t_start"] / scale, t0 + (m["t_start"] + m["profile"]["duration"]) / scale)
                      for m in emu.dynamixel.get(f"servos[{s.id}].moves")]
    return spans


def _covered(a: float, b: float, spans) -> float:
    """Length of [a, b] that the union of ``spans`` covers."""
    out, end = 0.0, a
    for s, e in sorted(spans):
        s, e = max(s, end), min(e, b)
        if e > s:
            out += e - s
            end = e
    return out


@pytest.mark.slow
def test_time_model_matches_the_executor(tmp_path):
    """The plan's estimate against what the executor did on the emulated rig, read from the
    instants the devices recorded (the emulators' logged moves on their emulated clocks, the
    simulated camera's exposures and transfers), not from the host's timing: the scan's rig time
    (first move's start to the last exposure's end) is never below the model, and in the
    overlapped scan the frames' transfers run while the rig moves to the next step, hiding at
    least half the modelled saving, where in the serial scan no transfer overlaps a move. Both
    scans run on one emulated rig, homed once; the serial one starts from the home configuration,
    as its plan assumes. (Host delays only lengthen the rig time and shift a transfer against its
    move by the host's scheduling latency, small beside a transfer: the checks hold on a loaded
    machine; the 5 percent figure at time scale 1 is measured by benchmarks/bench_planner.py.)"""
    scale = 20.0
    timing = {"readout_s": 0.2, "transfer_s": 1.0, "io_s": 0.0, "light_s": 0.0}
    folders = {}
    for overlap in (True, False):
        sub = tmp_path / ("o" if overlap else "s")
        sub.mkdir()
        job = make_job(sub, time_scale=scale, timing={**timing, "overlap": overlap})
        folders[overlap] = scanning.create_scan_from_job(sub / "scan", job, oracle=True)
    results = {}
    with scanning.open_rig(folders[True]) as rig:
        rig.connect()
        rig.home()
        emu, cam = rig.camera.emulated, rig.camera
        home = dict(zip(rig.kin.motion.names, map(float, rig.kin.motion.home)))     # the plans' start
        for overlap, folder in folders.items():
            man = folder.manifest()
            assert man.timing.overlap is overlap
            steps, sch = scanning.steps_of(folder)
            rig.move_joints(home)
            n_moves, n_cam = len(_move_spans(emu, rig.cfg)), len(cam.timeline)
            run_steps(rig, folder, steps, list(sch.exposure.bracket_s), joints=man.joints, overlap=overlap)
            moves = sorted(_move_spans(emu, rig.cfg))[n_moves:]
            shots = [e for e in list(cam.timeline)[n_cam:] if e[0] == "expose"]
            transfers = [e for e in list(cam.timeline)[n_cam:] if e[0] == "transfer"]
            assert len(shots) == len(transfers) == len(steps) * len(sch.exposure.bracket_s)
            rig_s = (shots[-1][2] - moves[0][0]) * scale
            hidden_s = sum(_covered(a, b, moves) for _, a, b in transfers) * scale
            results[overlap] = {"estimated_s": man.plan.estimated_s, "rig_s": rig_s, "hidden_s": hidden_s}
        rig.close()
    for overlap, r in results.items():
        assert r["rig_s"] >= 0.98 * r["estimated_s"], (overlap, results)
    saved_model = results[False]["estimated_s"] - results[True]["estimated_s"]
    assert saved_model > 4.0, results
    assert results[True]["hidden_s"] > 0.5 * saved_model, results
    assert results[False]["hidden_s"] < 0.05 * saved_model, results
