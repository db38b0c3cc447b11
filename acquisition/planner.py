"""The planner: schedule directions -> every joint solution of every step (rig kinematics) -> an
order of the steps and a choice among their equivalent solutions that minimises the scan time,
with the time estimate, what a naive order costs, and lower bounds.

Motion model: :class:`rig.motion.RigMotion` (one function for every transition cost; controllers
run concurrently, each waits for its slowest joint and settles once).

Time model (what the executor does, :mod:`acquisition.executor`). Per step: the move, then the
light on, the exposure bracket (each frame ``trigger_s`` from the trigger to the start of its
exposure, then the exposure and the sensor's ``readout_s``), the light off.
With ``overlap`` (the default), once the last shutter has closed and the light is off the next
move starts, while a worker transfers the frames out of the camera (``transfer_s`` per frame, when
the camera buffers them as gphoto2 cameras do), decodes, merges, writes and checksums them
(``io_s`` per frame). The next step's first exposure waits for the transfer (the camera talks to
one client at a time), and a step is handed to the worker once the previous step is journaled
(one step in flight). So with ``s_i`` the moment step i is handed to the worker::

    s_0 = M_0 + C
    s_i = s_{i-1} + max(max(M_i, X) + C, X + P)      (move or transfer, capture; or the worker)

with ``M_i`` the transition, ``C = light_s + sum(bracket) + n (trigger_s + readout_s)``, ``X = n transfer_s``
and ``P = n io_s``; the scan ends at ``s_last + X + P``. Without overlap every step costs
``M_i + C + X + P``. The ordering therefore sees the edge cost ``max(M, X)`` (a move shorter than
the transfer is free) and the rest is the same for every order.

Ordering and bounds: :mod:`acquisition.tour` (local search with the choice among equivalent
solutions inside it; entering, leaving and Held-Karp bounds on the same graph). The estimate is
the time model run on the chosen order and joint targets, which the executor then moves to
exactly (the plan's ``step_joints``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from btfrig.acquisition.schedule import Step


@dataclass(frozen=True)
class CaptureTiming:
    """Per-step and per-frame times that motion does not change.

    ``readout_s``: sensor readout per frame (the next exposure, and the next move, wait for it);
    ``transfer_s``: moving a frame from the camera to the host (overlaps the next move when the
    camera buffers its frames); ``io_s``: decoding, merging, writing and checksumming, per frame;
    ``light_s``: switching the LED on and off, per step; ``trigger_s``: from the trigger to the
    start of the exposure, per frame (the camera's trigger delay and its latency, the wired
    output's round trip for a line trigger).

    Where each comes from, per backend (docs/rig.md): a pylon camera reports ``SensorReadoutTime``
    (USB3) or ``ReadoutTimeAbs`` (GigE), its ``PayloadSize`` and link throughput (the transfer) and
    ``TriggerDelay`` (``btfrig devices`` prints them, scan.log's ``camera_timing`` records them);
    gphoto2 cameras report none; every scan logs what it measured (``frame_times``,
    :func:`acquisition.executor.measured_timing`), which is what to set the job's ``[timing]`` from.
    """

    readout_s: float = 0.05
    io_s: float = 0.02
    light_s: float = 0.01
    transfer_s: float = 0.0
    camera_buffers: bool = True
    overlap: bool = True
    trigger_s: float = 0.0

    @classmethod
    def from_spec(cls, spec) -> "CaptureTiming":
        """The timing of a job's (or a manifest's) :class:`~btfrig.formats.scan.TimingSpec`."""
        return cls(spec.readout_s, spec.io_s, spec.light_s, spec.transfer_s, spec.camera_buffers, spec.overlap,
                   spec.trigger_s)

    def step_s(self, bracket_s: list[float]) -> tuple[float, float]:
        """(exposure seconds, the rest of a step's capture seconds when nothing overlaps)."""
        n = len(bracket_s)
        return float(sum(bracket_s)), n * (self.trigger_s + self.readout_s + self.transfer_s + self.io_s) + self.light_s

    def parts(self, bracket_s: list[float]) -> tuple[float, float, float, float]:
        """(C exposures + trigger latency + readout + light, X deferred transfer, P processing,
        exposure seconds)."""
        n = len(bracket_s)
        exp = float(sum(bracket_s))
        C = self.light_s + exp + n * (self.trigger_s + self.readout_s)
        X = n * self.transfer_s
        if not self.camera_buffers:
            C, X = C + X, 0.0
        return C, X, n * self.io_s, exp


@dataclass
class PlannedStep:
    step: Step
    joints: dict[str, float]
    motion_s: float
    settle_s: float


@dataclass
class Plan:
    order: list[PlannedStep]
    unreachable: list[dict] = field(default_factory=list)
    estimated_s: float = 0.0
    breakdown: dict = field(default_factory=dict)
    naive_estimated_s: float = 0.0
    naive_breakdown: dict = field(default_factory=dict)
    lower_bound_s: float = 0.0
    planning_s: float = 0.0
    estimated_bytes: int | None = None
    serial_estimated_s: float = 0.0
    bounds: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    phases_s: dict = field(default_factory=dict)
    #: which kinematics the joint targets aim through: ``{"model": "nominal"}`` (the rig config)
    #: or a calibrated geometry (its parameters, the calibration's sha256, the views' planned
    #: residuals); see :func:`plan_scan`
    kinematics: dict = field(default_factory=lambda: {"model": "nominal"})
    #: per planned step (plan order), the angle in degrees between the schedule's view (light)
    #: and the direction the rig's chain gives at the planned joints with the light source the
    #: executor switches on (the verification's forward model); None for a plan without joints
    view_error_deg: np.ndarray | None = None
    light_error_deg: np.ndarray | None = None

    @property
    def steps(self) -> list[Step]:
        return [p.step for p in self.order]

    @property
    def gap_percent(self) -> float | None:
        """How far the estimate is above the best lower bound, in percent of the bound."""
        if self.lower_bound_s <= 0:
            return None
        return 100.0 * (self.estimated_s / self.lower_bound_s - 1.0)

    def __str__(self) -> str:
        d = self.summary()
        lines = [f"plan of {d['steps']} steps: {hms(d['estimated_s'])} estimated "
                 f"(motion {hms(d['breakdown']['motion_s'])}, settle {hms(d['breakdown']['settle_s'])}, "
                 f"exposure {hms(d['breakdown']['exposure_s'])}, io {hms(d['breakdown']['io_s'])})",
                 f"  view-major order {hms(d['naive_estimated_s'])}, lower bound {hms(d['lower_bound_s'])}"]
        if d["unreachable"]:
            lines.append(f"  {len(d['unreachable'])} unreachable steps, e.g. step {d['unreachable'][0]['step']}: "
                         f"{d['unreachable'][0]['reason']}")
        return "\n".join(lines)

    def summary(self) -> dict:
        gap = self.gap_percent
        return {
            "steps": len(self.order),
            "estimated_s": round(self.estimated_s, 3),
            "breakdown": {k: round(v, 3) for k, v in self.breakdown.items()},
            "naive_estimated_s": round(self.naive_estimated_s, 3),
            "naive_breakdown": {k: round(v, 3) for k, v in self.naive_breakdown.items()},
            "speedup_vs_naive": round(self.naive_estimated_s / self.estimated_s, 4) if self.estimated_s else None,
            "lower_bound_s": round(self.lower_bound_s, 3),
            "gap_percent": round(gap, 3) if gap is not None else None,
            "bounds_s": {k: round(v, 3) for k, v in self.bounds.items()},
            "serial_estimated_s": round(self.serial_estimated_s, 3),
            "overlap": bool(self.timing.get("overlap", False)),
            "timing": self.timing,
            "unreachable": self.unreachable,
            "planning_s": round(self.planning_s, 3),
            "planning_phases_s": {k: round(v, 4) for k, v in self.phases_s.items()},
            "solver": self.solver,
            "estimated_bytes": self.estimated_bytes,
            "kinematics": self.kinematics,
        }


def hms(seconds: float) -> str:
    """A duration as ``H:MM:SS.s`` (rounded to a tenth of a second first, so 59.96 s is
    ``0:01:00.0``, never ``0:00:60.0``)."""
    tenths = int(round(float(seconds) * 10.0))
    h, rest = divmod(tenths, 36000)
    m, t = divmod(rest, 600)
    return f"{h}:{m:02d}:{t / 10:04.1f}"


def MotionModel(kin):
    """The rig's motion model (:class:`rig.motion.RigMotion`) for kinematics ``kin``."""
    return kin.motion


# ---------------------------------------------------------------------------- time model
def timeline(motion_s: np.ndarray, settle_s: np.ndarray, timing: CaptureTiming, bracket_s: list[float],
             overlap: bool | None = None) -> tuple[float, dict]:
    """Total seconds of a scan whose transitions take ``motion_s + settle_s`` (one per step, the
    first from home), and its critical-path breakdown (motion, settle, exposure, io: everything
    else the scan waits for). See the module docstring for the recurrence."""
    overlap = timing.overlap if overlap is None else overlap
    n = len(motion_s)
    C, X, P, exp = timing.parts(bracket_s)
    br = {"motion_s": float(np.sum(motion_s)), "settle_s": float(np.sum(settle_s)),
          "exposure_s": n * exp, "io_s": 0.0}
    if n == 0:
        return 0.0, br
    M = np.asarray(motion_s, float) + np.asarray(settle_s, float)
    if not overlap:
        total = float(M.sum()) + n * (C + X + P)
        br["io_s"] = total - br["motion_s"] - br["settle_s"] - br["exposure_s"]
        return total, br
    # s: when a step's worker job is submitted (its exposures done, the one before it journaled)
    total = float(M[0] + C + np.maximum(np.maximum(M[1:], X) + C, X + P).sum() + X + P)
    br["io_s"] = total - br["motion_s"] - br["settle_s"] - br["exposure_s"]
    return total, br


# ---------------------------------------------------------------------------- solving the steps
def _unreachable_record(s: Step, reason: str) -> dict:
    return {"step": s.index, "view_index": s.view_index, "light_index": s.light_index,
            "view": [s.view.theta_deg, s.view.phi_deg], "light": [s.light.theta_deg, s.light.phi_deg],
            **({"scale_index": s.scale_index} if s.scale_index is not None else {}),
            "reason": reason}


def schedule_axes(kin, steps: list[Step]) -> np.ndarray | None:
    """(n, J) the values of the joints the schedule sets at each step (a ``[scale]``'s joint at
    the step's setting, NaN elsewhere; :func:`rig.ik.solve_candidates`' ``axes``), or None when
    no step sets one."""
    names = list(kin.nominal.names)
    if not any(s.axes for s in steps):
        return None
    A = np.full((len(steps), len(names)), np.nan)
    for i, s in enumerate(steps):
        for joint, v in s.axes.items():
            if joint not in names:
                raise ValueError(f"step {s.index}: the schedule sets joint {joint!r}, which rig "
                                 f"{kin.nominal.name!r} does not have (its joints: {', '.join(names)})")
            A[i, names.index(joint)] = v
    return A


def solve_steps(kin, steps: list[Step]):
    """Every joint solution of every step (vectorised, :func:`rig.ik.solve_candidates`), and the
    unreachable steps with their reasons (vectorised reason codes, :class:`rig.ik.Reasons`,
    formatted here for the plan's records). Returns (candidates, unreachable records, stats)."""
    from btfrig.rig.ik import solve_candidates

    m = kin.motion
    V = np.array([[s.view.theta_deg, s.view.phi_deg] for s in steps], float).reshape(-1, 2)
    L = np.array([[s.light.theta_deg, s.light.phi_deg] for s in steps], float).reshape(-1, 2)
    C = solve_candidates(kin, V, L, m, axes=schedule_axes(kin, steps))
    bad_idx = np.flatnonzero(~C.solved())
    bad = [_unreachable_record(steps[i], C.reasons.text(int(i))) for i in bad_idx]
    return C, bad, {"unreachable_by_reason": C.reasons.counts(bad_idx)}


def group_nodes(C, reachable: np.ndarray) -> tuple[list[list[int]], list[np.ndarray], list[np.ndarray]]:
    """Steps with identical joint solutions form one node (captured one after the other, the
    lights switched without a move). Returns (steps of each node, candidates, free directions)."""
    rows = C.rows()
    key_of: dict[bytes, int] = {}
    nodes: list[list[int]] = []
    cands, coefs = [], []
    for i in np.flatnonzero(reachable):
        a, b = rows[i], rows[i + 1]
        J = C.joints[a:b]
        F = C.coef[a:b]
        key = np.round(np.nan_to_num(np.hstack([J, F]), nan=1e9), 6).tobytes() + bytes([b - a])
        u = key_of.get(key)
        if u is None:
            key_of[key] = u = len(nodes)
            nodes.append([])
            cands.append(J)
            coefs.append(F)
        nodes[u].append(int(i))
    return nodes, cands, coefs


def greedy_configs(g, order: list[int]) -> np.ndarray:
    """What a plain script does in a given node order: each move to the solution nearest the
    previous position (free families slid from there, joints that may stay left where they are).

    Between two consecutive nodes whose candidates are plain (no joint that may stay, no free
    family) the choice depends only on the previous candidate, so those transition costs are
    computed together, candidate by candidate, and the walk only looks them up."""
    from btfrig.acquisition.tour import realise
    from btfrig.rig.ik import slide_free

    m = g.motion
    n, J = len(order), len(g.home)
    out = np.zeros((n, J))
    if n == 0:
        return out
    K = np.array([len(g.cands[u]) for u in order])
    plain = np.array([not (np.isnan(g.cands[u]).any() or np.any(g.coefs[u])) for u in order])
    both = np.flatnonzero(plain[1:] & plain[:-1]) + 1          # positions k with k-1 and k plain
    row = np.full(n, -1)
    row[both] = np.arange(len(both))
    lookup = None
    if len(both):
        kmax = int(K[plain].max())
        A = np.full((n, kmax, J), np.inf)
        for k in np.flatnonzero(plain):
            A[k, :K[k]] = g.cands[order[k]]
        lookup = np.full((len(both), kmax, kmax), np.inf)
        for lo in range(0, len(both), 256):                    # in cache-sized blocks
            b = both[lo:lo + 256]
            c = m.cost(np.where(np.isinf(A[b - 1]), 0.0, A[b - 1])[:, :, None, :],
                       np.where(np.isinf(A[b]), 0.0, A[b])[:, None, :, :])
            lookup[lo:lo + 256] = np.where(np.arange(A.shape[1])[None, None, :] < K[b][:, None, None], c, np.inf)
    prev, j = g.home, -1
    for k, u in enumerate(order):
        if row[k] >= 0 and j >= 0:
            j = int(np.argmin(np.round(lookup[row[k], j], 9)))      # ties (1e-9 s) to the first
            out[k] = prev = g.cands[u][j]
            continue
        Cu = realise(prev[None, :], g.cands[u])
        j = int(np.argmin(np.round(m.cost(prev[None, :], Cu), 9)))
        pt = Cu[j]
        if np.any(g.coefs[u][j]):
            pt = slide_free(m, prev, pt, g.coefs[u][j], None)
        out[k] = prev = pt
        if not plain[k]:
            j = -1
    return out


def _step_sequence(nodes, order, configs):
    """Node order -> (step indices in order, configuration of each step)."""
    seq, cfg = [], []
    for pos, u in enumerate(order):
        for s in nodes[u]:
            seq.append(s)
            cfg.append(configs[pos])
    return seq, np.array(cfg).reshape(len(seq), configs.shape[1] if len(configs) else 0)


def _moves(m, home, cfg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(cfg) == 0:
        return np.zeros(0), np.zeros(0)
    prev = np.vstack([home[None, :], cfg[:-1]])
    return m.split(prev, cfg)


def _grouped_by_manual(m, seq: list, cfg: np.ndarray) -> list[tuple[list, np.ndarray]]:
    """The steps of ``seq`` (configurations ``cfg``) regrouped so that the manual joints (a person
    sets them: each change costs its ``manual_s``) visit each setting once: stable-sorted by the
    manual joints' values, ascending and descending (the order within a setting is the tour's).
    Empty for a rig without manual joints."""
    idx = [i for i in range(len(m.names)) if m.manual[i]]
    if not idx or len(seq) < 2:
        return []
    keys = np.round(cfg[:, idx], 6)
    out = []
    for sign in (1.0, -1.0):
        order = np.lexsort((sign * keys).T[::-1])      # stable: the tour's order within a setting
        out.append(([seq[k] for k in order], cfg[order]))
    return out


#: CPU seconds beyond ``budget_s`` a plan may take in all (kinematics, graph, bounds, estimate).
PLAN_SLACK_S = 2.0
#: CPU seconds kept for what follows the ordering's last check of its deadline (its last exact
#: assignment of a large graph, the estimate and the verification of the chosen path).
TAIL_S = 0.6
#: Configurations the verification is timed on before the ordering (to reserve its time).
VERIFY_SAMPLE = 512


def plan_scan(kin, steps: list[Step], bracket_s: list[float], timing: CaptureTiming = CaptureTiming(),
              budget_s: float = 3.0, seed: int = 0) -> Plan:
    """Order ``steps`` for the rig ``kin`` (a :class:`rig.kinematics.Kinematics`).

    ``budget_s`` is the ordering's work budget in seconds (deterministic for a given ``seed``:
    see :mod:`acquisition.tour`); the whole plan (its kinematics, graph, bounds and estimates
    included) stops the ordering by ``budget_s + PLAN_SLACK_S`` CPU seconds after it started, so a
    slow machine or a large schedule gets a shorter search (the plan's ``solver.stopped_by`` says
    so), not a longer wait.
    """
    from btfrig.acquisition import tour

    t0 = time.perf_counter()
    c0 = time.process_time()
    phases = {}                      # CPU seconds of each phase
    m = kin.motion
    C, bad, stats = solve_steps(kin, steps)
    phases["kinematics"] = time.process_time() - c0
    t1 = time.process_time()
    reachable = C.solved()
    nodes, cands, coefs = group_nodes(C, reachable)
    Cc, X, P, _ = timing.parts(bracket_s)
    floor = X if timing.overlap else 0.0
    g = tour.Graph(m, m.home.copy(), cands, coefs, floor)
    phases["graph"] = time.process_time() - t1
    # the schedule's own (view-major) order, node by node, as the plain script would take it
    naive_nodes = sorted(range(g.n), key=lambda u: min(nodes[u]))
    # what does not depend on the ordering first: the naive order's estimate and the bounds
    t1 = time.process_time()
    naive_cfg = greedy_configs(g, naive_nodes)
    nseq, ncfg = _step_sequence(nodes, naive_nodes, naive_cfg)
    nm, ns = _moves(m, g.home, ncfg)
    naive_est, naive_br = timeline(nm, ns, timing, bracket_s)
    phases["naive"] = time.process_time() - t1
    t1 = time.process_time()
    bounds = _bounds(g, nodes, int(reachable.sum()), timing, bracket_s)
    phases["bounds"] = time.process_time() - t1
    # what the estimate after the ordering costs: the naive order's timeline again, and the
    # verification's forward model of every step at every light source, timed on a sample of the
    # naive order's configurations (a large schedule on a rig of many sources: seconds)
    t1 = time.process_time()
    sample = min(len(nseq), VERIFY_SAMPLE)
    _verify(kin, steps, nseq[:sample], ncfg[:sample])
    verify_s = (time.process_time() - t1) * len(nseq) / max(sample, 1)
    tail = TAIL_S + 2.0 * phases["naive"] + 1.5 * verify_s
    phases["tail_reserved"] = round(tail, 4)
    t1 = time.process_time()
    # the ordering gets what is left of the plan's time
    best = tour.solve(g, budget_s, seed=seed, initial=naive_nodes, deadline_cpu=c0 + budget_s + PLAN_SLACK_S - tail)
    phases["solve"] = time.process_time() - t1
    t1 = time.process_time()
    seq, cfg = _step_sequence(nodes, best.order, best.configs)
    mot, st = _moves(m, g.home, cfg)
    est, br = timeline(mot, st, timing, bracket_s)
    if naive_est < est:                         # never plan worse than the plain order
        seq, cfg, mot, st, est, br = nseq, ncfg, nm, ns, naive_est, naive_br
    grouped = False
    for cand in _grouped_by_manual(m, seq, cfg):
        gm, gs = _moves(m, g.home, cand[1])
        gest, gbr = timeline(gm, gs, timing, bracket_s)
        if gest < est:                          # each manual setting visited once, when that is faster
            (seq, cfg), mot, st, est, br, grouped = cand, gm, gs, gest, gbr, True
    if m.manual.any():
        stats = {**stats, "manual_grouped": grouped}
    serial, _ = timeline(mot, st, timing, bracket_s, overlap=False)
    ev, el = _verify(kin, steps, seq, cfg)
    phases["estimate"] = time.process_time() - t1
    for k_, b in bounds.items():
        if b > est * (1 + 1e-9) + 1e-6:
            raise AssertionError(f"planner: the {k_} bound {b:.6f} s exceeds the plan {est:.6f} s")
        bounds[k_] = min(b, est)                # equal up to rounding when the bound is tight
    planned = [PlannedStep(steps[s], dict(zip(m.names, map(float, cfg[k]))), float(mot[k]), float(st[k]))
               for k, s in enumerate(seq)]
    solver = {k: v for k, v in best.stats.items()}
    solver.update(stats, budget_s=budget_s, seed=seed, path_cost_s=round(best.cost_s, 4))
    plan = Plan(order=planned, unreachable=bad, estimated_s=est, breakdown=br, naive_estimated_s=naive_est,
                naive_breakdown=naive_br, lower_bound_s=max(bounds.values()) if bounds else 0.0,
                serial_estimated_s=serial, bounds=bounds, solver=solver,
                timing={"readout_s": timing.readout_s, "transfer_s": timing.transfer_s, "io_s": timing.io_s,
                        "light_s": timing.light_s, "trigger_s": timing.trigger_s,
                        "camera_buffers": timing.camera_buffers, "overlap": timing.overlap})
    plan.phases_s = phases
    plan.kinematics = aim_record(kin, ev, el, np.array([steps[s].view.theta_deg <= 0.0 for s in seq], bool))
    plan.view_error_deg, plan.light_error_deg = np.asarray(ev, float), np.asarray(el, float)
    plan.planning_s = time.perf_counter() - t0
    phases["total_cpu"] = time.process_time() - c0
    return plan


def _bounds(g, nodes, n_steps: int, timing: CaptureTiming, bracket_s) -> dict[str, float]:
    """Scan-time lower bounds: path bounds of the ordering graph plus what every order pays."""
    from btfrig.acquisition import tour

    if n_steps == 0:
        return {}
    C, X, P, _ = timing.parts(bracket_s)
    path = tour.lower_bounds(g)
    if timing.overlap:
        # every step captures (C); a step after one at the same configuration waits for its
        # predecessor's transfer (X); the last worker job ends the scan (X + P)
        fixed = n_steps * C + (n_steps - g.n) * X + X + P
        out = {k: v + fixed for k, v in path.items()}
        out["worker"] = n_steps * (X + P) + C          # the worker's own work, after a first capture
    else:
        fixed = n_steps * (C + X + P)
        out = {k: v + fixed for k, v in path.items()}
    return out


def aim_record(kin, view_err: np.ndarray, light_err: np.ndarray, pole: np.ndarray) -> dict:
    """What a plan records of the kinematics its joint targets aim through: the nominal model, or
    the calibrated geometry with the view error it cannot aim away (``aim_floor_deg``) and the
    planned steps' largest view errors under it (all, and those of the views off the ``pole``)
    and light errors (the light's elevation is the LED's)."""
    if getattr(kin, "geometry", None) is None:
        return {"model": "nominal"}
    out = {"model": "calibrated", "geometry": kin.geometry.as_dict(), "aim_floor_deg": round(kin.aim_floor_deg, 5)}
    if len(view_err):
        off = view_err[~pole]
        out.update(view_error_deg_max=round(float(np.max(view_err)), 5),
                   view_error_deg_max_off_pole=round(float(np.max(off)), 7) if len(off) else None,
                   light_error_deg_max=round(float(np.max(light_err)), 5))
    return out


def _verify(kin, steps, seq, cfg) -> tuple[np.ndarray, np.ndarray]:
    """Every planned configuration produces its step's directions within the rig's tolerances,
    with the light source the executor will switch on (the nearest one at that pose) and inside
    the joint limits; a failure here is a planner bug, reported as such. Returns each step's view
    and light errors (degrees)."""
    from btfrig.rig.chain import angle_deg, sph

    if not seq:
        return np.zeros(0), np.zeros(0)
    k = kin.k
    V = np.array([[steps[s].view.theta_deg, steps[s].view.phi_deg] for s in seq])
    L = np.array([[steps[s].light.theta_deg, steps[s].light.phi_deg] for s in seq])
    vs, ls = sph(V[:, 0], V[:, 1]), sph(L[:, 0], L[:, 1])
    ev, el = kin.errors(cfg, vs, ls)
    lim = np.all((cfg >= kin.motion.lo - 1e-6) & (cfg <= kin.motion.hi + 1e-6), axis=1)
    bad = np.flatnonzero((ev > kin.view_tolerance_deg + 1e-9) | (el > k.light_tolerance_deg + 1e-9) | ~lim)
    if len(bad):
        i = int(bad[0])
        raise AssertionError(f"planner: step {steps[seq[i]].index} planned at {cfg[i].tolist()} misses its "
                             f"directions (view {ev[i]:.4f} deg, light {el[i]:.4f} deg off) or a limit")
    return ev, el
