"""The chain geometry solve (calibration/chain_geometry.py): its time and its error per parameter
on every kind of shipped chain, against deliberate errors of known size.

For each chain (the default gantry-turntable-arcs rig, Bonn03-like, Yale03-like, the seed CUReT99
and a CUReT-like five-axis sample robot with links off the sample centre), board poses are made
from the chain with errors (axis tips of 0.3-1 deg, zero offsets of about 0.5 deg, one link 1 mm
long) at joint rows where the camera sees the board, with the noise of a ChArUco pose fit at a few
hundred mm (0.002 deg, 0.01 mm across, 0.1 mm in depth) and its covariance; the solve gets the
nominal chain and those poses. ``extra`` of each figure: every fitted parameter's true value,
solved value, error, reported standard deviation and coverage ``|error| / sd``; the parameters
held (not separable) with the reason; the singular values' range and the condition number; the
aim error (view direction through the nominal and through the calibrated chain against the
truth, max over 500 fresh joint rows).

    uv run python -m benchmarks --only chain_geometry      # or: uv run python benchmarks/bench_chain_geometry.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: chain -> (rig file, the truth's errors)
CASES = {
    "default": ("configs/sim-rig.toml", {"camera.zero": 5.0, "turntable.zero": 0.5, "turntable.tip_x_deg": 0.6,
                                         "camera.tip_z_deg": 0.3, "camera:camera.z_mm": 1.0}),
    "bonn03": ("configs/bonn03-rig.toml", {"camera.zero": 8.0, "tilt.zero": 0.5, "tilt.tip_z_deg": 0.7,
                                           "spin.tip_x_deg": 0.4, "yaw.zero": -0.5, "spin.z_mm": 1.0}),
    "yale03": ("configs/yale03-rig.toml", {"tilt.zero": 0.5, "tilt.tip_z_deg": 0.8, "pan.tip_y_deg": -0.4,
                                           "pan.zero": 0.5, "pan.z_mm": 1.0}),
    "curet99": ("configs/seed/curet99-rig.toml", {"camera.zero": 0.5, "tilt.zero": -0.5, "tilt.tip_z_deg": 0.6,
                                                  "spin.tip_y_deg": 0.4, "yaw.zero": 0.5, "spin.z_mm": 1.0}),
    "curet-like": ("tests/data/rigs/curet-like-rig.toml",
                   {"base.zero": 0.5, "shoulder.zero": -0.5, "elbow.tip_x_deg": 0.5, "wrist.zero": 0.5,
                    "wrist.tip_z_deg": 1.0, "roll.tip_x_deg": 0.3, "camera_arm.zero": 0.5, "elbow.z_mm": 1.0}),
}
SD = np.r_[[3e-5] * 3, 0.01, 0.01, 0.1]
POSES = {"tiny": 20, "default": 40, "full": 80}


def rows(chain, n: int, seed: int) -> np.ndarray:
    """Joint rows at which the camera sees the board (view elevation below the chain's limit); a
    robot's joints near home, its base following the camera."""
    from btfrig.calibration.chain_geometry import camera_index, view_directions

    rng = np.random.default_rng(seed)
    cam = camera_index(chain)
    out = np.zeros((0, len(chain.joints)))
    while len(out) < n:
        q = np.stack([rng.choice(j.settings, 400) if j.settings else rng.uniform(max(j.min, -180.0),
                                                                                 min(j.max, 180.0), 400)
                      for j in chain.joints], axis=1)
        if "base" in chain.index:
            i = chain.index
            q[:, i["base"]] = q[:, i["camera_arm"]] + rng.normal(0.0, 15.0, 400)
            q[:, i["shoulder"]], q[:, i["elbow"]] = rng.normal(0.0, 5.0, (2, 400))
            q[:, i["wrist"]] = rng.uniform(15.0, 75.0, 400)
        v = view_directions(chain, q, cam)
        out = np.concatenate([out, q[np.degrees(np.arccos(np.clip(v[:, 2], -1, 1))) < chain.limits.max_view_theta_deg]])
    return out[:n]


def poses(truth, Q: np.ndarray, seed: int) -> list:
    from btfrig.calibration import geometry as G
    from btfrig.calibration.chain_geometry import board_poses, camera_index

    rng = np.random.default_rng(seed)
    R, t = board_poses(truth, Q, camera_index(truth))
    return [G.ViewPose(f"v{i}", {n: float(q) for n, q in zip(truth.names, Q[i])},
                       np.r_[G._rotvec(R[i]), t[i]] + rng.normal(0.0, SD), np.diag(SD ** 2)) for i in range(len(Q))]


def case(name: str, n: int, repeats: int) -> tuple[list[float], dict]:
    import btfrig
    from btfrig.calibration.chain_geometry import aim_error_deg, solve_chain_geometry
    from btfrig.rig.chain import Chain
    from btfrig.rig.chain_geometry import perturbed_chain

    path, errors = CASES[name]
    cfg = btfrig.load_rig(ROOT / path)
    nominal = Chain(cfg.chain)
    truth = perturbed_chain(nominal, errors)
    views = poses(truth, rows(nominal, n, 0), 1)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        sol = solve_chain_geometry(cfg, views)
        times.append(time.perf_counter() - t0)
    fresh = rows(nominal, 500, 7)
    per = {p: {"true": errors.get(p, 0.0), "value": sol.values[p], "error": sol.values[p] - errors.get(p, 0.0),
               "sd": s, "coverage": abs(sol.values[p] - errors.get(p, 0.0)) / s, "unit": sol.units[p]}
           for p, s in sol.stdev.items()}
    cov = [v["coverage"] for v in per.values()]
    return times, {"poses": n, "parameters": len(sol.values), "fitted": len(sol.stdev), "held": sol.held,
                   "injected": errors, "per_parameter": per,
                   "coverage_max": max(cov), "coverage_rms": float(np.sqrt(np.mean(np.square(cov)))),
                   "within_3sd": sum(c <= 3.0 for c in cov), "singular_values": [min(sol.singular_values),
                                                                                 max(sol.singular_values)],
                   "condition": sol.condition,
                   "aim_error_deg": {"nominal_max": float(aim_error_deg(truth, nominal, fresh).max()),
                                     "calibrated_max": float(aim_error_deg(truth, perturbed_chain(nominal, sol.values),
                                                                           fresh).max())},
                   "residual_per_joint": {"before": sol.per_joint_before, "after": sol.per_joint_after}}


def run(size: str, repeats: int) -> list:
    """Figures for the benchmark runner (the module docstring)."""
    import scipy.optimize  # noqa: F401  (imported before the first solve is timed)

    from benchmarks import Figure

    n = POSES.get(size, POSES["default"])
    figs = []
    for name in CASES:
        times, extra = case(name, n, repeats)
        figs.append(Figure(f"chain_geometry.{name}", f"{name} chain, {n} synthetic board poses with a pose fit's "
                           f"noise, {extra['fitted']} of {extra['parameters']} parameters fitted", times, extra=extra))
    return figs


def main() -> int:
    for f in run("default", 1):
        e = f.extra
        print(f"{f.name}: {f.median:.2f} s, {e['fitted']} fitted / {len(e['held'])} held, condition "
              f"{e['condition']:.3g}, coverage max {e['coverage_max']:.2f} ({e['within_3sd']} of {e['fitted']} within "
              f"3 sd), aim {e['aim_error_deg']['nominal_max']:.3f} -> {e['aim_error_deg']['calibrated_max']:.4f} deg")
        for p in e["injected"]:
            v = e["per_parameter"][p]
            print(f"    {p:<22} true {v['true']:+.3f} error {v['error']:+.5f} sd {v['sd']:.5f} {v['unit']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
