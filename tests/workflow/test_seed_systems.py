"""The survey's systems shipped in configs/seed ([FH09] Tables 1-2): every scan job loads with its
rig and schedule, and plans (slow: each is a whole night)."""

from __future__ import annotations

from pathlib import Path

import pytest

from btfrig.job import load_job

SEED = Path(__file__).resolve().parents[2] / "configs" / "seed"
JOBS = sorted(p.stem for p in SEED.glob("*-scan.toml"))


def test_the_seed_systems_are_there():
    assert JOBS == ["bonn03-scan", "bonn05-scan", "curet99-scan", "kth-tips-scan", "kuleth05-scan",
                    "light-stage-scan", "mit06-scan", "newyork03-scan", "rutgers-skin-scan", "yale03-scan"]


@pytest.mark.parametrize("job", JOBS)
def test_each_seed_job_loads(job):
    j = load_job(SEED / f"{job}.toml")
    n = len(j.schedule.pairs) if j.schedule.pairs is not None else j.schedule.views.count() * j.schedule.lights.count()
    n *= j.schedule.n_scales
    assert n == {"bonn03-scan": 81 * 81, "bonn05-scan": 151 * 151, "yale03-scan": 90 * 120,
                 "kuleth05-scan": 44184, "curet99-scan": 205, "kth-tips-scan": 3 * 3 * 9, "mit06-scan": 13 * 100,
                 "rutgers-skin-scan": 3 * 10, "light-stage-scan": 5 * 156, "newyork03-scan": 22 * 22}[job]


@pytest.mark.slow
@pytest.mark.parametrize("job", JOBS)
def test_each_seed_job_plans(job):
    from btfrig.scanning.plan import plan_job

    j = load_job(SEED / f"{job}.toml")
    # a short ordering budget: what is checked (every step placed or refused, the night's estimate)
    # does not depend on how long the order is improved; the jobs' own 3 s each are a night's choice
    plan = plan_job(j, budget_s=0.2)
    assert plan.estimated_s > 0 and len(plan.order) + len(plan.unreachable) > 0
    assert len(plan.order) >= 0.95 * (len(plan.order) + len(plan.unreachable))


def test_curet99_pairs_are_its_camera_positions_and_all_reachable():
    # every pair's view-light angle is one of the 7 manual camera positions (22.5 k deg from the
    # lamp), within 85 deg, and the rig reaches all 205: the robot's three rotations (a ZYZ
    # decomposition) at the camera setting of that angle, the pair's angle matched within the
    # tolerances (the closed form asked an exact match: 138 of the 205 written to 4 decimals
    # were unreachable)
    import numpy as np

    from btfrig.acquisition.planner import solve_steps
    from btfrig.rig.chain import sph
    from btfrig.rig.kinematics import Kinematics

    j = load_job(SEED / "curet99-scan.toml")
    steps = j.schedule.steps()
    assert len(steps) == 205
    V = sph([s.view.theta_deg for s in steps], [s.view.phi_deg for s in steps])
    L = sph([s.light.theta_deg for s in steps], [s.light.phi_deg for s in steps])
    gam = np.degrees(np.arccos(np.clip(np.sum(V * L, 1), -1, 1)))
    k = np.round(gam / 22.5)
    assert np.all(np.abs(gam - 22.5 * k) < 1e-3) and set(k.astype(int)) == set(range(1, 8))
    assert max(max(s.view.theta_deg, s.light.theta_deg) for s in steps) <= 85.0
    kin = Kinematics(j.rig)
    C, bad, _ = solve_steps(kin, steps)
    assert bad == [] and C.solved().all()
    # the camera joint at the setting of each pair's angle (camera-lamp angle = 90 - setting)
    cam = kin.nominal.index["camera"]
    rows = C.rows()
    for i in range(205):
        q = C.joints[rows[i]:rows[i + 1], cam]
        assert np.allclose(q, 90.0 - 22.5 * k[i])


def test_a_camera_setting_far_from_the_pair_names_the_angle_it_misses():
    # a pair at 30 deg apart: the nearest camera setting (22.5) is 7.5 deg off, and says so
    import numpy as np

    from btfrig.rig.ik import solve_candidates
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(load_job(SEED / "curet99-scan.toml").rig)
    C = solve_candidates(kin, np.array([[0.0, 0.0]]), np.array([[30.0, 0.0]]))
    assert not C.solved()[0]
    assert "7.50 deg off" in C.reasons.text(0)


def test_a_scale_axis_is_not_enumerated_by_the_inverse_kinematics():
    # KTH-TIPS' camera distance (a manual prismatic joint with 9 settings, schedule_axis) is the
    # schedule's to set: it stays at its home in every solution, and no two solutions of a step
    # differ by it alone (enumerating its 9 settings made 9 x the solutions of every step: a Bonn
    # 81 x 81 night on this rig did not finish planning)
    import numpy as np

    from btfrig.rig.ik import solve_candidates
    from btfrig.rig.kinematics import Kinematics

    rig = load_job(SEED / "kth-tips-scan.toml").rig
    V = np.array([[0.0, 0.0], [22.5, 90.0], [22.5, 270.0]] * 3)
    L = np.repeat(np.array([[7.5, 180.0], [45.0, 0.0], [45.0, 90.0]]), 3, axis=0)
    kin = Kinematics(rig)
    C = solve_candidates(kin, V, L)
    assert C.solved().all()
    k = kin.nominal.index["scale"]
    assert np.all(C.joints[:, k] == 300.0)
    others = np.delete(C.joints, k, axis=1)
    rows = {(int(s),) + tuple(np.round(np.nan_to_num(r, nan=1e9), 6)) for s, r in zip(C.step, others)}
    assert len(rows) == len(C.step)
