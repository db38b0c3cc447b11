"""Scan reports: figures a person looks at, and the numbers behind them.

``report/figure.png``      measured (rectified) vs reconstructed images for a few (view, light) pairs,
                           with the per-pixel Delta E*ab of the model against the measurement
                           (texels not measured: grey, left out of every mean), and the ground
                           truth where the scan has one
``report/mae_per_view.png`` MAE in CIE Lab per view ([FH09] Fig. 10): one marker per view and
                           series, not joined (the views are directions, not a sequence)
``report/report.json`` / ``report/report.md`` the figures' numbers
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from btfrig.core.color import srgb_encode
from btfrig.core.io import atomic_path, write_bytes_atomic, write_json_atomic
from btfrig.formats.btfzarr import open_btf, open_store
from btfrig.formats.scan import ScanFolder
from btfrig.models.metrics import (
    REFLECTANCE_WHITE,
    default_white,
    linear_rgb_to_lab,
    mae_lab,
    mae_lab_per_view,
)
from btfrig.runtime import device_rig, progress_bar  # noqa: F401 - part of this facade

if TYPE_CHECKING:
    pass


def to_display(rgb: np.ndarray, white: float) -> np.ndarray:
    """Scene-linear RGB -> sRGB-encoded display values in [0, 1] (white -> 1)."""
    return srgb_encode(np.asarray(rgb, np.float64) / white)


def pick_pairs(view_dirs: np.ndarray, light_dirs: np.ndarray, n: int = 4) -> list[tuple[int, int]]:
    """A few (view, light) pairs spread over the schedule: from near-normal to the most grazing."""
    nv, nl = len(view_dirs), len(light_dirs)
    vs = np.unique(np.linspace(0, nv - 1, n).round().astype(int))
    ls = np.unique(np.linspace(0, nl - 1, n).round().astype(int))
    return [(int(v), int(ls[k % len(ls)])) for k, v in enumerate(vs)]


def delta_e_image(ref: np.ndarray, est: np.ndarray, white: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Per-texel Delta E*ab of ``est`` against ``ref``; NaN where ``valid`` is false (not measured)."""
    de = np.linalg.norm(linear_rgb_to_lab(ref, white) - linear_rgb_to_lab(est, white), axis=-1)
    if valid is not None:
        de = np.where(np.asarray(valid, bool), de, np.nan)
    return de


#: marker per series of the per-view plot (no line: the views are categories)
MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def mae_per_view_figure(series: dict[str, list[float]], title: str | None = None, styles: dict[str, str] | None = None):
    """The per-view MAE figure (:func:`plot_mae_per_view`) as a matplotlib Figure."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), dpi=100)
    ax = fig.subplots()
    n = max((len(v) for v in series.values()), default=0)
    for i, (label, values) in enumerate(series.items()):
        marker = (styles or {}).get(label, MARKERS[i % len(MARKERS)]).rstrip("-:.")
        ax.plot(np.arange(len(values)), values, marker=marker or "o", linestyle="none", label=label, ms=4)
    ax.set_xlabel("view (index into the btf.zarr view table; 0 = the top of the hemisphere): each a direction, "
                  "not a sequence")
    ax.set_ylabel("MAE in CIE Lab (Delta E*ab) over the\nview's measured texels and its lights")
    if n and n <= 40:
        ax.set_xticks(np.arange(n))
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_mae_per_view(path: Path, series: dict[str, list[float]], title: str | None = None,
                      styles: dict[str, str] | None = None) -> Path:
    """One series of markers per comparison of per-view MAE in CIE Lab against the view index of
    the btf.zarr view table (0 = its first view, the top of the hemisphere), as in [FH09] Fig. 10,
    not joined by lines: the views are directions, and a line between two of them means nothing.
    Written whole or not at all."""
    fig = mae_per_view_figure(series, title, styles)
    with atomic_path(Path(path), ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return Path(path)


def write_report(out_dir: Path, btf: np.ndarray, recon: np.ndarray, view_dirs: np.ndarray,
                 light_dirs: np.ndarray, model_info: dict, truth: np.ndarray | None = None,
                 extra: dict | None = None, valid: np.ndarray | None = None,
                 reflectance: bool = False) -> dict:
    """Figures and numbers of a model against the measured BTF (and the truth, when given).

    ``valid``: texels left out of every MAE (clipped, unmeasured). ``reflectance``: the BTF is on
    a radiometric calibration's reflectance scale, so the CIE Lab white is the perfect diffuse
    white (1); otherwise the brightest valid measured texel."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    white = REFLECTANCE_WHITE if reflectance else default_white(btf, valid)
    per_view = mae_lab_per_view(btf, recon, white, valid)
    result = {
        "model": model_info,
        "white": white,
        "white_is": "perfect diffuse white (reflectance scale)" if reflectance else "brightest valid texel",
        "valid_fraction": 1.0 if valid is None else float(np.mean(valid)),
        "mae_lab_model_vs_measured": float(np.nanmean(per_view)),
        "mae_lab_model_vs_measured_per_view": per_view.tolist(),
        **(extra or {}),
    }
    if truth is not None:
        pv_truth = mae_lab_per_view(truth, btf, white, valid)
        result["mae_lab_measured_vs_truth"] = float(np.nanmean(pv_truth))
        result["mae_lab_measured_vs_truth_per_view"] = pv_truth.tolist()
        result["mae_lab_model_vs_truth"] = mae_lab(truth, recon, white, valid)

    pairs = pick_pairs(view_dirs, light_dirs)
    rows = ["measured", "reconstructed", "Delta E*ab"] + (["truth"] if truth is not None else [])
    labels = {"Delta E*ab": "Delta E*ab,\nmodel vs measured"}
    from matplotlib.figure import Figure

    import matplotlib

    fig = Figure(figsize=(2.4 * len(pairs) + 1.0, 2.5 * len(rows)), layout="constrained")
    axes = fig.subplots(len(rows), len(pairs), squeeze=False)
    de_max = 10.0
    cmap = matplotlib.colormaps["magma"].copy()
    cmap.set_bad("#9a9a9a")                            # not measured: grey, left out of the means
    result["pairs"] = []
    for c, (v, l) in enumerate(pairs):
        ok = None if valid is None else np.asarray(valid[v, l], bool)
        de = delta_e_image(btf[v, l], recon[v, l], white, ok)
        finite = de[np.isfinite(de)]
        de_mean = float(finite.mean()) if finite.size else float("nan")
        result["pairs"].append({"view": v, "light": l, "delta_e_mean": de_mean,
                                "measured_fraction": 1.0 if ok is None else float(ok.mean())})
        # Display white per column: the 99th percentile of the measured image's brightest channel,
        # so a specular image and a dim grazing one are both readable and colours do not clip
        # (the scale is per column, printed above it).
        disp_white = float(max(np.percentile(btf[v, l].max(axis=-1), 99), 1e-12))
        panels = [to_display(btf[v, l], disp_white), to_display(recon[v, l], disp_white), de]
        if truth is not None:
            panels.append(to_display(truth[v, l], disp_white))
        for r, img in enumerate(panels):
            ax = axes[r, c]
            if rows[r] == "Delta E*ab":
                im = ax.imshow(np.ma.masked_invalid(img), cmap=cmap, vmin=0, vmax=de_max, interpolation="nearest")
                ax.set_title(f"this image's mean {de_mean:.2f}", fontsize=8)
            else:
                if ok is not None and not ok.all():
                    img = np.where(ok[..., None], img, 0.6)   # not measured: grey
                ax.imshow(img, interpolation="nearest")
            if r == 0:
                ax.set_title(f"view {v} ({view_dirs[v, 0]:.0f}, {view_dirs[v, 1]:.0f})\n"
                             f"light {l} ({light_dirs[l, 0]:.0f}, {light_dirs[l, 1]:.0f})\n"
                             f"display white {disp_white:.3g}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(labels.get(rows[r], rows[r]))
    fig.colorbar(im, ax=axes[2, -1], shrink=0.9, label="Delta E*ab (grey: not measured)")
    fig.suptitle(f"{model_info.get('method', 'model')} ({model_info.get('compression_ratio', float('nan')):.1f}:1): "
                 f"MAE {result['mae_lab_model_vs_measured']:.2f} in CIE Lab, model vs measured, the mean over every "
                 f"view, light and measured texel ({100 * result['valid_fraction']:.0f} % measured); each Delta E "
                 "panel's mean is that image's alone", fontsize=9)
    with atomic_path(out_dir / "figure.png", ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)

    series = {"model vs measured": per_view.tolist()}
    if truth is not None:
        series["measured vs truth"] = result["mae_lab_measured_vs_truth_per_view"]
    plot_mae_per_view(out_dir / "mae_per_view.png", series, styles={"measured vs truth": "s"})

    result["figures"] = [str((out_dir / "figure.png").resolve()), str((out_dir / "mae_per_view.png").resolve())]
    write_json_atomic(out_dir / "report.json", result)
    md = [f"# Report: {model_info.get('method', 'model')}", "",
          "| quantity | value |", "|---|---|",
          f"| MAE CIE Lab, model vs measured | {result['mae_lab_model_vs_measured']:.3f} |"]
    if truth is not None:
        md += [f"| MAE CIE Lab, measured vs truth | {result['mae_lab_measured_vs_truth']:.3f} |",
               f"| MAE CIE Lab, model vs truth | {result['mae_lab_model_vs_truth']:.3f} |"]
    for k, v in model_info.items():
        md.append(f"| model {k} | {v} |")
    for k, v in (extra or {}).items():
        if not isinstance(v, (list, dict)):
            md.append(f"| {k} | {v} |")
    cov = (extra or {}).get("uncertainty_coverage")
    if cov:
        lo, hi = cov["range"]
        md += ["", f"Per-texel uncertainty: the share of texels whose error against the truth is within one "
                   f"standard deviation (accepted {lo:.2f}-{hi:.2f}; a normal error: 0.683)", "",
               "| quantity | within 1 sd | within 2 sd | median sd | median abs error | texels |", "|---|---|---|---|---|---|"]
        for k in ("reflectance", "view_theta", "view_azimuth", "light_theta", "light_azimuth"):
            c = cov.get(k) or {}
            if c.get("coverage") is None:
                continue
            md.append(f"| {k} | {c['coverage']:.3f} | {c['coverage_2sd']:.3f} | {c['median_sd']:.3g} | "
                      f"{c['median_abs_error']:.3g} | {c['n']} |")
        vs = cov.get("view_states") or {}
        if vs.get("n"):
            md += ["", f"View directions per joint state (its texels share one pose error): {vs['n']} states, "
                       f"{vs['coverage']:.2f} within the 68.3 % ellipse of their covariance."]
    md += ["", "![figure](figure.png)", "", "![MAE per view](mae_per_view.png)", ""]
    if (extra or {}).get("uncertainty_figure"):
        md += ["![uncertainty](uncertainty.png)", ""]
        result["figures"].append(extra["uncertainty_figure"])
    write_bytes_atomic(out_dir / "report.md", "\n".join(md).encode())
    return result


def report(folder: ScanFolder, model, model_info: dict, extra: dict | None = None) -> dict:
    """The scan's report in ``report/``: the model against the measured BTF, and against the
    simulator's truth when the folder has one on the same scale (at the nominal directions and at
    every texel's own).

    Parameters
    ----------
    folder : ScanFolder
        A rectified scan folder.
    model : BTFModel
        A model of its BTF.
    model_info : dict
        What the report says of the model (``method``, ``stored_bytes``, ``compression_ratio``, ...).
    extra : dict, optional
        Further numbers for the report (the demo's timings, registration).

    Returns
    -------
    dict
        The errors (MAE CIE Lab of the model against the measured BTF, of both against the truth
        where there is one), ``model_info``, ``extra`` and ``figures`` (the files written).
    """
    from btfrig.processing.report import write_report

    folder.check_layout()                # writes go into the folder itself, never through a link
    data = open_btf(folder.btf_path)
    truth_path = folder.root / "truth" / "btf.zarr"
    truth = None
    extra = dict(extra or {})
    if truth_path.exists():
        ref = open_btf(truth_path)
        if ref.reflectance == data.reflectance:
            truth = ref.btf
        else:
            # the truth is on the reflectance scale; a BTF rectified without a radiometric
            # calibration is in the camera's units, and comparing the two would be meaningless
            extra["truth_not_compared"] = "the BTF is not on the truth's reflectance scale (no radiometric calibration)"
    extra["directions"] = data.attrs.get("directions", "nominal")
    texel_path = folder.root / "truth" / "btf_texel_dirs.zarr"
    if truth is not None and texel_path.exists():
        from btfrig.models.metrics import REFLECTANCE_WHITE, default_white
        from btfrig.processing.accuracy import mae_against_truth

        white = REFLECTANCE_WHITE if data.reflectance else default_white(data.btf, data.valid)
        pv = mae_against_truth(data, texel_path, white)
        # like with like: the truth at the directions each texel was measured at
        extra.update({"mae_lab_measured_vs_truth_texel_dirs": float(np.nanmean(pv)),
                      "truth_texel_dirs": str(texel_path),
                      "mae_lab_measured_vs_truth_texel_dirs_per_view": pv.tolist()})
    root = open_store(folder.btf_path)
    coverage = None
    if "btf_sd" in root:
        if truth is not None and texel_path.exists() and (folder.root / "truth" / "truth.json").exists():
            from btfrig.processing.accuracy import uncertainty_coverage

            coverage = uncertainty_coverage(folder)
            extra["uncertainty_coverage"] = coverage
        fig_path = uncertainty_figure(folder.root / "report" / "uncertainty.png", root, data.view_dirs,
                                      data.light_dirs, coverage)
        extra["uncertainty_figure"] = str(fig_path.resolve())
        extra["uncertainty"] = dict(root.attrs).get("uncertainty")
    return write_report(folder.root / "report", data.btf, model.reconstruct(), data.view_dirs,
                        data.light_dirs, model_info, truth, extra, valid=data.valid,
                        reflectance=data.reflectance)


def uncertainty_figure(path: Path, root, view_dirs: np.ndarray, light_dirs: np.ndarray,
                       coverage: dict | None = None) -> Path:
    """``report/uncertainty.png``: the per-texel standard deviation of the reflectance (relative to
    the value, green channel) of four images, the view and light directions' (theta and azimuth
    arc, degrees) of the first, and -- with the simulator's truth -- the coverage: the share of
    texels whose error is within one standard deviation, against the accepted band
    (:data:`~btfrig.processing.accuracy.COVERAGE_RANGE`).

    Parameters
    ----------
    path : Path
        The PNG to write.
    root : zarr.Group
        The open ``btf.zarr`` (with ``btf_sd``, ``view_dir_sd_deg``, ``light_dir_sd_deg``).
    view_dirs, light_dirs : ndarray
        The nominal direction tables (titles).
    coverage : dict, optional
        :func:`~btfrig.processing.accuracy.uncertainty_coverage`'s result.

    Returns
    -------
    Path
    """
    from matplotlib.figure import Figure

    from btfrig.processing.accuracy import COVERAGE_RANGE

    measured = np.asarray(root["measured"][...], bool)
    pairs = [p for p in pick_pairs(view_dirs, light_dirs) if measured[p]] or \
        [tuple(int(i) for i in np.argwhere(measured)[0])] if measured.any() else []
    fig = Figure(figsize=(11.5, 5.6), layout="constrained")
    axes = fig.subplots(2, 4, squeeze=False)
    for c in range(4):
        ax = axes[0, c]
        ax.set_xticks([])
        ax.set_yticks([])
        if c >= len(pairs):
            ax.set_visible(False)
            continue
        v, l = pairs[c]
        val = np.asarray(root["btf"][v, l, :, :, 1], np.float64)
        sd = np.asarray(root["btf_sd"][v, l, :, :, 1], np.float64)
        rel = 100.0 * sd / np.where(val > 0, val, np.nan)
        im = ax.imshow(np.ma.masked_invalid(rel), cmap="viridis", interpolation="nearest",
                       vmin=0.0, vmax=float(np.nanpercentile(rel, 99)) if np.isfinite(rel).any() else 1.0)
        ax.set_title(f"reflectance sd / value (%), G\nview {v} ({view_dirs[v, 0]:.0f}, {view_dirs[v, 1]:.0f}) "
                     f"light {l} ({light_dirs[l, 0]:.0f}, {light_dirs[l, 1]:.0f})", fontsize=8)
        fig.colorbar(im, ax=ax, shrink=0.8)
    if pairs:
        v, l = pairs[0]
        for c, (name, k, label) in enumerate((("view_dir_sd_deg", 0, "view theta"),
                                              ("view_dir_sd_deg", 1, "view azimuth (arc)"),
                                              ("light_dir_sd_deg", 0, "light theta"))):
            ax = axes[1, c]
            m = np.asarray(root[name][v, l, :, :, k], np.float64)
            im = ax.imshow(np.ma.masked_invalid(m), cmap="cividis", interpolation="nearest")
            ax.set_title(f"{label} sd (deg), image ({v}, {l})", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            fig.colorbar(im, ax=ax, shrink=0.8)
    ax = axes[1, 3]
    if coverage:
        names = [k for k in ("reflectance", "view_theta", "view_azimuth", "light_theta", "light_azimuth")
                 if coverage.get(k, {}).get("coverage") is not None]
        vals = [coverage[k]["coverage"] for k in names]
        ax.axhspan(*COVERAGE_RANGE, color="#cfe8cf", label=f"accepted {COVERAGE_RANGE[0]:.2f}-{COVERAGE_RANGE[1]:.2f}")
        ax.axhline(0.683, color="#2a7a2a", lw=0.8, ls="--", label="normal: 0.683")
        ax.bar(range(len(names)), vals, color=["#3465a4" if COVERAGE_RANGE[0] <= x <= COVERAGE_RANGE[1] else "#cc0000"
                                               for x in vals])
        ax.set_xticks(range(len(names)), [n.replace("_", "\n") for n in names], fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("share of texels with |error| <= 1 sd")
        ax.legend(fontsize=7, loc="lower right")
        ax.set_title("coverage against the simulator's truth", fontsize=8)
    else:
        ax.set_axis_off()
        ax.text(0.5, 0.5, "no truth: coverage not checked", ha="center", va="center", fontsize=9)
    fig.suptitle("Per-texel uncertainty (1 sd, linearised propagation of the calibration's and the "
                 "measurement's covariances)", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path
