"""A figure of a rig's kinematic chain (``btfrig plan JOB --chain-figure FIGURE.png``), drawn from
the chain itself (:class:`rig.chain.Chain` at its joints' home readings): the sample (a square in
its frame), every joint's axis through its frame (coloured by what moves it: a GRBL axis, a
DYNAMIXEL servo, the operator), the links from each frame to its parent, every camera (its centre
and the line of sight to the sample centre), every light source (a distant one drawn at the
cameras' distance along its direction, a near one where it is) and a kaleidoscope's planar
mirrors with the real camera its virtual cameras reflect. Lengths in mm, the world frame (z up)
at the sample centre."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from btfrig.core.io import atomic_path

_DRIVER_COLOUR = {"grbl": "#1f77b4", "dynamixel": "#ff7f0e", "manual": "#d62728"}


def chain_figure(rig, title: str | None = None, joints: dict[str, float] | None = None):
    """The chain of ``rig`` (a :class:`rig.config.RigConfig`) as a matplotlib Figure (no pyplot),
    at the joints' home readings or at ``joints`` (name -> reading; the others at home)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from btfrig.rig.chain import Chain

    ch = Chain(rig.chain)
    Q = ch.home[None, :].copy()
    for name, v in (joints or {}).items():
        if name in ch.index and v is not None and np.isfinite(v):
            Q[0, ch.index[name]] = float(v)
    where = "at the first planned step" if joints else "at home"
    frames = list(range(len(ch.frame_names)))
    poses = ch.poses(Q, frames)
    C, A = ch.camera_world(np.repeat(Q, len(ch.cameras), 0), np.arange(len(ch.cameras)))
    reach = float(np.max(np.linalg.norm(C, axis=1))) if len(C) else 500.0
    reach = max(reach, 100.0)
    fig = Figure(figsize=(7.5, 6.5), dpi=100)
    ax = fig.add_subplot(projection="3d")
    # links: each frame to its parent
    for f in frames[1:]:
        p = poses[ch.frame_parent[f]][1][0]
        q = poses[f][1][0]
        if np.linalg.norm(q - p) > 1e-6:
            ax.plot(*np.stack([p, q]).T, color="0.4", lw=1.5)
    # the sample: a square in its frame's xy plane
    RS, tS = poses[ch.sample][0][0], poses[ch.sample][1][0]
    h = 0.12 * reach
    sq = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0], [-h, -h, 0]], float)
    ax.plot(*(tS + sq @ RS.T).T, color="k", lw=2)
    ax.quiver(*tS, *(RS[:, 2] * 0.25 * reach), color="k", arrow_length_ratio=0.15)
    ax.quiver(*tS, *(RS[:, 0] * 0.18 * reach), color="0.5", arrow_length_ratio=0.15)
    # joint axes through their frames, offset a little along the axis index so coincident ones show
    used = set()
    for k, j in enumerate(ch.joints):
        R, t = poses[j.child][0][0], poses[j.child][1][0]
        a = R @ j.axis
        L = (0.45 + 0.08 * k) * reach
        col = _DRIVER_COLOUR.get(j.driver_kind, "#2ca02c")
        used.add(j.driver_kind)
        style = "-" if j.revolute else "--"
        ax.plot(*np.stack([t - a * L, t + a * L]).T, color=col, lw=2, ls=style)
        ax.text(*(t + a * L * 1.04), f"{j.name}", color=col, fontsize=7)
    # cameras
    for c, centre in zip(ch.cameras, C):
        ax.scatter(*centre, color="#9467bd", s=30, marker="s")
        ax.plot(*np.stack([centre, tS]).T, color="#9467bd", lw=0.8, ls=":")
    if len(ch.cameras) <= 8:
        for c, centre in zip(ch.cameras, C):
            ax.text(*centre, f" {c.name}", color="#9467bd", fontsize=7)
    # light sources
    L = ch.light_world(np.repeat(Q, len(ch.sources), 0), np.arange(len(ch.sources)),
                       np.repeat(tS[None, :], len(ch.sources), 0))
    P = []
    for i, s in enumerate(ch.sources):
        if s.position is not None:
            R, t = poses[s.frame][0][0], poses[s.frame][1][0]
            P.append(t + R @ s.position)
        else:
            P.append(tS + L[i] * 0.9 * reach)
    P = np.array(P)
    ax.scatter(*P.T, color="#bcbd22", s=10 if len(P) > 20 else 40, marker="o", edgecolors="k", linewidths=0.3)
    # planar mirrors (a kaleidoscope's leaves): each its facet's outline (or, unbounded, a patch of
    # its plane near the sample), and the real camera whose reflections the virtual cameras are
    mirrored = [leaf.directions for leaf in list(rig.chain.camera_arrays) + list(rig.chain.led_domes)
                if leaf.directions.sampling == "mirrors"]
    for dset in mirrored[:1]:
        for m in dset.mirrors:
            if m.outline_mm is not None:          # a bounded facet: its outline
                quad = np.asarray(list(m.outline_mm) + [m.outline_mm[0]], float)
                ax.plot(*quad.T, color="#17becf", lw=1.5)
                continue
            p0 = np.asarray(m.point_mm, float)
            n = np.asarray(m.normal, float) / np.linalg.norm(m.normal)
            e1 = np.cross(n, [0.0, 0.0, 1.0])
            e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-9 else np.array([1.0, 0.0, 0.0])
            e2 = np.cross(n, e1)
            e2 = e2 if e2[2] >= 0 else -e2
            w, hgt = 0.15 * reach, 0.35 * reach
            quad = np.array([p0 - w * e1, p0 + w * e1, p0 + w * e1 + hgt * e2, p0 - w * e1 + hgt * e2, p0 - w * e1])
            ax.plot(*quad.T, color="#17becf", lw=1.5)
        ax.scatter(*np.asarray(dset.camera_mm, float), color="k", s=40, marker="s")
        ax.text(*np.asarray(dset.camera_mm, float), " real camera", fontsize=7)
    lim = 1.05 * max(reach, float(np.abs(P).max()) if len(P) else 0.0)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-0.3 * lim, lim)
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.set_zlabel("z mm")
    ax.set_box_aspect((1, 1, 0.65))
    ax.view_init(elev=22, azim=-60)
    handles = [Line2D([], [], color=_DRIVER_COLOUR.get(k, "#2ca02c"), lw=2,
                      label={"grbl": "joint on GRBL", "dynamixel": "joint on a DYNAMIXEL", "manual":
                             "joint set by hand"}.get(k, k)) for k in sorted(used)]
    handles += [Line2D([], [], color="k", lw=2, label="sample (z: its normal)"),
                Line2D([], [], color="#9467bd", marker="s", ls="none", label=f"camera ({len(ch.cameras)})"),
                Line2D([], [], color="#bcbd22", marker="o", ls="none", label=f"light source ({len(ch.sources)})")]
    if mirrored:
        handles.append(Line2D([], [], color="#17becf", lw=1.5, label="planar mirror (virtual cameras: reflections)"))
    ax.legend(handles=handles, loc="upper left", fontsize=7)
    n_j = len(ch.joints)
    ax.set_title(title or (f"{ch.name}: {n_j} joint{'s' if n_j != 1 else ''} {where} "
                           f"({', '.join(j.name for j in ch.joints)})" if n_j else f"{ch.name}: nothing moves"),
                 fontsize=9)
    fig.tight_layout()
    return fig


def write_chain_figure(path: Path, rig, title: str | None = None, joints: dict[str, float] | None = None) -> Path:
    """Write :func:`chain_figure` as PNG, whole or not at all."""
    fig = chain_figure(rig, title, joints)
    with atomic_path(Path(path), ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return Path(path)
