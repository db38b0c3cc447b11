"""What a rig reaches over the view x light hemisphere (``btfrig plan JOB --reach FIGURE.png``).

Every pair of a view grid (rings of ``view_step_deg`` in theta and ``view_phi_step_deg`` in phi,
theta 0 .. 90) and a light grid (the same with the light steps) is put to the rig's inverse
kinematics at once (:func:`rig.ik.solve_candidates`, vectorised; a dome's nearest camera and
flash within the tolerances, :class:`rig.dome.DomeKinematics`), and each pair is reachable or not
with the first reason that ruled it out (the view out of the rig's elevations, no camera position,
no light near enough, the camera occluding the light, a joint limit, ...). Nothing is ordered or
timed: this is the rig, not a schedule.

The figure: the views on a polar map (radius theta_v, angle phi_v) coloured by the fraction of
the light grid reachable from each, and for six views spread over the hemisphere the light
hemisphere (radius theta_i, angle phi_i) coloured by reach and reason. The numbers are
:meth:`ReachMap.summary` (``--json``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from btfrig.core.errors import InputError
from btfrig.core.io import atomic_path

REACHABLE = "reachable"
#: a dome's reasons (it has no inverse kinematics: the nearest camera, the nearest flash)
_DOME_NO_CAMERA = "no camera near enough"
_DOME_NO_LIGHT = "no light near enough"


def hemisphere_grid(theta_step_deg: float, phi_step_deg: float) -> np.ndarray:
    """(n, 2) theta, phi degrees: the pole once, then rings every ``theta_step_deg`` up to 90
    (90 included when the step divides it), each ring every ``phi_step_deg``."""
    if not (0 < theta_step_deg <= 90 and 0 < phi_step_deg <= 180):
        raise InputError(f"reach grid steps {theta_step_deg:g} / {phi_step_deg:g} deg: theta step in (0, 90], "
                         "phi step in (0, 180]")
    thetas = np.arange(theta_step_deg, 90.0 + 1e-9, theta_step_deg)
    phis = np.arange(0.0, 360.0 - 1e-9, phi_step_deg)
    rows = [(0.0, 0.0)] + [(float(t), float(p)) for t in thetas for p in phis]
    return np.array(rows, float)


@dataclass
class ReachMap:
    rig: str
    views: np.ndarray            # (V, 2) theta, phi deg
    lights: np.ndarray           # (L, 2)
    status: np.ndarray           # (V, L) int: 0 reachable, k > 0 the reason labels[k]
    labels: list[str]            # labels[0] == "reachable"

    @property
    def reachable(self) -> np.ndarray:
        return self.status == 0

    def counts(self, status: np.ndarray | None = None) -> dict[str, int]:
        s = self.status if status is None else status
        n = np.bincount(s.ravel(), minlength=len(self.labels))
        return {self.labels[k]: int(n[k]) for k in range(len(self.labels)) if n[k]}

    def summary(self) -> dict:
        """The map's numbers: the grids, the reachable fraction, the pairs by reason, and per view
        the reachable lights and the reasons of the others."""
        return {"rig": self.rig, "views": len(self.views), "lights": len(self.lights),
                "pairs": int(self.status.size), "reachable": int(self.reachable.sum()),
                "reachable_fraction": float(self.reachable.mean()) if self.status.size else 0.0,
                "by_reason": self.counts(),
                "max_view_theta_reached_deg": float(self.views[self.reachable.any(1), 0].max())
                if self.reachable.any() else None,
                "max_light_theta_reached_deg": float(self.lights[self.reachable.any(0), 0].max())
                if self.reachable.any() else None,
                "per_view": [{"view": [float(v[0]), float(v[1])], "reachable": int(self.reachable[i].sum()),
                              "by_reason": self.counts(self.status[i])} for i, v in enumerate(self.views)]}


def reach_map(rig, view_step_deg: float = 15.0, light_step_deg: float = 5.0, view_phi_step_deg: float = 30.0,
              light_phi_step_deg: float = 10.0) -> ReachMap:
    """The :class:`ReachMap` of ``rig`` (a :class:`rig.config.RigConfig`) on the two grids."""
    V = hemisphere_grid(view_step_deg, view_phi_step_deg)
    L = hemisphere_grid(light_step_deg, light_phi_step_deg)
    vi, li = np.repeat(np.arange(len(V)), len(L)), np.tile(np.arange(len(L)), len(V))
    if rig.is_array:
        return _dome_map(rig, V, L, vi, li)
    from btfrig.rig.ik import _LABEL, solve_candidates
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(rig)
    C = solve_candidates(kin, V[vi], L[li])
    ok = C.solved()
    bits = list(_LABEL)
    labels = [REACHABLE] + [_LABEL[b] for b in bits]
    status = np.zeros(len(vi), int)
    code = C.reasons.code
    for k in range(len(bits) - 1, -1, -1):       # the first reason in the table's order wins
        status[(code & bits[k]) != 0] = k + 1
    status[ok] = 0
    status[~ok & (status == 0)] = labels.index(_LABEL[bits[-1]])    # (no reason recorded: no solution)
    return ReachMap(rig.name, V, L, status.reshape(len(V), len(L)), labels)


def _dome_map(rig, V, L, vi, li) -> ReachMap:
    from btfrig.rig.chain import angle_deg, sph
    from btfrig.rig.dome import DomeKinematics

    kin = DomeKinematics(rig)
    cams = np.array([sph(d.theta_deg, d.phi_deg) for d in kin.cameras])
    flashes = np.array([sph(d.theta_deg, d.phi_deg) for d in kin.flashes])
    ev = angle_deg(sph(V[:, 0], V[:, 1])[:, None, :], cams[None, :, :]).min(1)
    el = angle_deg(sph(L[:, 0], L[:, 1])[:, None, :], flashes[None, :, :]).min(1)
    labels = [REACHABLE, _DOME_NO_CAMERA, _DOME_NO_LIGHT]
    bad_v = ev[vi] > kin.dome.view_tolerance_deg
    bad_l = el[li] > kin.dome.light_tolerance_deg
    status = np.where(bad_v, 1, np.where(bad_l, 2, 0))
    return ReachMap(rig.name, V, L, status.reshape(len(V), len(L)), labels)


_COLOURS = ["#2ca02c", "#7f7f7f", "#bcbd22", "#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#1f77b4", "#e377c2",
            "#17becf"]


def reach_figure(m: ReachMap, title: str | None = None):
    """The map as a matplotlib Figure (no pyplot)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(13, 6.5), dpi=100)
    gs = fig.add_gridspec(2, 5)
    ax = fig.add_subplot(gs[:, :2], projection="polar")
    frac = m.reachable.mean(1)
    sc = ax.scatter(np.radians(m.views[:, 1]), m.views[:, 0], c=frac, cmap="viridis", vmin=0, vmax=1, s=60,
                    edgecolors="k", linewidths=0.3)
    ax.set_ylim(0, 92)
    ax.set_title("views (radius theta_v, angle phi_v):\nfraction of the light grid reachable", fontsize=9)
    fig.colorbar(sc, ax=ax, shrink=0.7, pad=0.1)
    # six views spread over the hemisphere: the nearest grid views to these
    want = np.array([[0, 0], [30, 0], [45, 90], [60, 180], [75, 270], [90, 0]], float)
    from btfrig.rig.chain import angle_deg, sph

    Vu = sph(m.views[:, 0], m.views[:, 1])
    picks = list(dict.fromkeys(int(np.argmin(angle_deg(Vu, sph(t, p)))) for t, p in want))
    used = sorted(set(np.unique(m.status[picks]).tolist()) | {0})
    colours = np.array([_COLOURS[k % len(_COLOURS)] for k in range(len(m.labels))])
    for n, i in enumerate(picks):
        a = fig.add_subplot(gs[n // 3, 2 + n % 3], projection="polar")
        a.scatter(np.radians(m.lights[:, 1]), m.lights[:, 0], c=colours[m.status[i]], s=6, linewidths=0)
        v = m.views[i]
        a.plot([np.radians(v[1])], [v[0]], marker="*", color="k", ms=9)
        a.set_ylim(0, 92)
        a.set_yticklabels([])
        a.set_xticklabels([])
        a.set_title(f"lights at view ({v[0]:g}, {v[1]:g}): {int(m.reachable[i].sum())}/{len(m.lights)}", fontsize=8)
    handles = [Line2D([], [], marker="o", ls="none", color=colours[k], label=m.labels[k]) for k in used]
    handles.append(Line2D([], [], marker="*", ls="none", color="k", label="the view"))
    fig.legend(handles=handles, loc="lower right", fontsize=8, ncol=2)
    s = m.summary()
    fig.suptitle(title or f"{m.rig}: reachable {s['reachable']} of {s['pairs']} view x light pairs "
                          f"({100 * s['reachable_fraction']:.1f} %)", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    return fig


def write_reach_figure(path: Path, m: ReachMap, title: str | None = None) -> Path:
    """Write :func:`reach_figure` as PNG, whole or not at all."""
    fig = reach_figure(m, title)
    with atomic_path(Path(path), ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return Path(path)
