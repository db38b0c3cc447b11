"""Does a short settle score better because the vibration blur is a low-pass filter?

Reads a finished ``btfrig tradeoff`` study folder whose cache holds the same measured pairs
captured at two or more waits after the move (the settle knob: ``--quick`` measures x 0.25 and
x 1). Each truth image of the study (``cache/truth``) is matched to the cached rectified images of
its pair (the smallest Delta E); for every pair with two capture variants it prints and plots

* the error of the least blurred capture after a Gaussian blur of sigma texels (0 ... 2), and
* the paired difference, most blurred capture minus least blurred one.

If a plain Gaussian blur of about the same size lowers the error as much as the vibration does,
the settle row's gain is the blur smoothing what the truth (a texel's area mean) does not have,
not a better capture.

    uv run python benchmarks/settle_lowpass.py STUDY_DIR OUT.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from btfrig.core.checked import read_npy, read_npz
from btfrig.core.io import atomic_path, open_regular, read_json_object, read_regular_file, write_json_atomic
from btfrig.core.limits import MAX_DOCUMENT_BYTES
from btfrig.models.metrics import mae_lab
from btfrig.study.measure import MAX_STUDY_ARRAY_BYTES

SIGMAS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)


def _cached(root: Path) -> dict:
    """{(view key, light key): {since key: (image, valid)}} of the study's rectified images."""
    out: dict = {}
    for j in sorted((root / "cache" / "images").rglob("*.json")):
        keys = read_json_object(j, MAX_DOCUMENT_BYTES)["keys"]
        with open_regular(j.with_suffix(".npz")) as fh:
            z = read_npz(fh, j.with_suffix(".npz"), MAX_STUDY_ARRAY_BYTES)
        for i, (lk, sk) in enumerate(keys):
            out.setdefault((j.parent.name, lk), {})[sk] = (z["images"][i].astype(np.float64), z["valid"][i])
    return out


def _wait_ms(since_key: str) -> float:
    return float(since_key[:-2]) if since_key.endswith("ms") else float("inf")     # "settled": longest


def analyse(root: Path) -> dict:
    white = read_json_object(root / "tradeoff.json", 1 << 30)["evaluation"]["white"]
    imgs = _cached(root)

    def err(t, x, ok):
        return mae_lab(t[None], x[None], white, valid=ok[None])

    rows = []
    for p in sorted((root / "cache" / "truth").glob("*.npy")):
        for t in read_npy(read_regular_file(p, MAX_STUDY_ARRAY_BYTES), p):
            scored = [(err(t, *next(iter(v.values()))), k) for k, v in imgs.items()
                      if next(iter(v.values()))[0].shape == t.shape]
            if not scored:
                continue
            e, key = min(scored)
            if e > 15 or len(imgs[key]) < 2 or key in {r[0] for r in rows}:
                continue                      # not a measured pair, or captured once only
            rows.append((key, t))
    curve, paired = [], []
    for key, t in rows:
        var = imgs[key]
        order = sorted(var, key=_wait_ms)
        least, most = var[order[-1]], var[order[0]]
        curve.append([err(t, cv2.GaussianBlur(least[0].astype(np.float32), (0, 0), s).astype(np.float64)
                          if s else least[0], least[1]) for s in SIGMAS])
        paired.append(err(t, *most) - err(t, *least))
    curve = np.asarray(curve)
    d = np.asarray(paired)
    gain = curve - curve[:, :1]
    return {"pairs": len(rows), "sigmas_texel": list(SIGMAS), "mae_vs_sigma": curve.mean(0).tolist(),
            "blur_minus_none": gain.mean(0).tolist(),
            "blur_minus_none_se": (gain.std(0, ddof=1) / np.sqrt(len(rows))).tolist(),
            "most_minus_least_blurred": float(d.mean()), "most_minus_least_blurred_se": float(d.std(ddof=1) / np.sqrt(len(d)))}


def figure(res: dict, out: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.subplots()
    ax.errorbar(res["sigmas_texel"], res["blur_minus_none"], yerr=res["blur_minus_none_se"], marker="o",
                label="least blurred capture + a Gaussian blur of sigma texels (paired, +- SE)")
    ax.axhline(res["most_minus_least_blurred"], color="#c00", ls="--",
               label=f"the vibration-blurred capture (a shorter wait): {res['most_minus_least_blurred']:+.3f} "
                     f"+- {res['most_minus_least_blurred_se']:.3f}")
    ax.axhline(0.0, color="#555", lw=0.8)
    ax.set_xlabel("Gaussian blur of the rectified image (texels)")
    ax.set_ylabel("Delta E*ab against the truth, minus the least blurred capture's")
    ax.set_title(f"{res['pairs']} measured pairs captured at two waits", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    with atomic_path(out, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)


if __name__ == "__main__":
    study, out = Path(sys.argv[1]), Path(sys.argv[2])
    res = analyse(study)
    figure(res, out)
    write_json_atomic(out.with_suffix(".json"), res)
    print(json.dumps(res, indent=1))
