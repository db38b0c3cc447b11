"""Where a simulated scan's reflectance error comes from, and how well btf.zarr's ``btf_sd`` covers it.

For each image named on the command line (``VIEW,LIGHT``) of a rectified simulated scan, the scene
is rendered again at the image's true pose through the true camera with nothing of the measurement
in it (no noise, no vignetting, no saturation; full-colour pixels, the camera's 2 x 2 samples a
pixel), rectified with the true camera and put on the reflectance scale with the true light: the
*camera's own target*, what the measurement would give if nothing in it erred. The same image is
also passed through an RGGB mosaic and a bilinear demosaic (the scan's demosaic is LibRaw's
bilinear one). Printed per image, as RMS relative differences over the valid texels:

* ``demosaic``: the demosaiced target against the target (the colour mosaic's sampling);
* ``rest``: the measured cube against the demosaiced target (noise, calibration, registration);
* ``definition``: the target against the truth (``truth/btf_texel_dirs.zarr``: on a relief an
  orthographic, point-sampled texel mean, not what a camera sees);

and the share of texels within one and two of the stored standard deviations against the target
and against the truth. docs/formats.md quotes these for the demo job's woven fabric.

    uv run python benchmarks/uncertainty_split.py SCAN_DIR 0,0 0,7 5,6 ...
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

_BILINEAR = {0: np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float32) / 4,
             1: np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], np.float32) / 4}


def split(scan_dir: Path, images: list[tuple[int, int]]) -> dict:
    from btfrig.calibration.camera import CameraModel
    from btfrig.core.directions import Direction
    from btfrig.formats.btfzarr import open_btf, open_store
    from btfrig.formats.scan import ScanFolder
    from btfrig.processing.accuracy import load_truth
    from btfrig.rectify.warp import apply_map, texel_map
    from btfrig.runtime import scan_manifest
    from btfrig.sim import truth as st
    from btfrig.sim.render import CameraPose, SceneRenderer
    from btfrig.sim.sensor import cfa_index

    folder = ScanFolder(Path(scan_dir))
    root = open_store(folder.btf_path)
    ref = open_btf(folder.root / "truth" / "btf_texel_dirs.zarr", allow_sparse=True)
    truth = load_truth(folder)
    scene = scan_manifest(folder).scene
    n_x = int(root["btf"].shape[3])
    K = np.asarray(truth["camera"]["K"], float)
    dist = np.asarray(truth["camera"]["dist"] or [0.0] * 5, float)
    w, h = scene.camera.image_size
    cam = CameraModel("LENSMODEL_OPENCV5", [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist[:5]], (w, h), "scene truth")
    clean = scene.model_copy(update={"effects": [e for e in scene.effects
                                                 if e not in ("vignetting", "sensor_noise", "saturation")]})
    renderer = SceneRenderer(clean, supersample=2)
    cfa = cfa_index(scene.sensor.bayer, h, w)
    q0 = st._texel_points(scene, n_x, 1)
    rows, within = [], {"target": [], "target_2sd": [], "truth": [], "truth_2sd": []}
    wanted = set(images)
    for rec in truth["image_poses"]:
        v, l = int(rec["view_index"]), int(rec["light_index"])
        if (v, l) not in wanted or not rec.get("true_lights"):
            continue
        R = np.asarray(rec["pose"]["R"], float)
        C = np.asarray(rec["pose"]["center_mm"], float)
        tmap = texel_map(cam, np.concatenate([cv2.Rodrigues(R)[0].ravel(), -R @ C]), tuple(scene.sample.size_mm), n_x)
        th, ph, level = rec["true_lights"][0][:3]
        light = Direction(float(th), float(ph))
        img = renderer.render(CameraPose(R=R, C=C), [(light, float(level))])
        dem = np.empty_like(img)
        for c in range(3):
            dem[..., c] = cv2.filter2D(img[..., c] * (cfa == c), -1, _BILINEAR[int(c == 1)], borderType=cv2.BORDER_REFLECT)
        scale = (scene.lights.intensity * st._incidence_cos(scene, light, q0))[..., None]
        target = apply_map(tmap, img)[0] / scale
        demosaiced = apply_map(tmap, dem)[0] / scale
        val = np.asarray(root["btf"][v, l], float)
        sd = np.asarray(root["btf_sd"][v, l], float)
        tv = np.asarray(ref.btf[v, l], float)
        ok = (np.asarray(root["valid"][v, l], bool)[..., None] & np.isfinite(val) & np.isfinite(tv)
              & np.isfinite(target) & (sd > 0))

        def rel(a, b):
            return float(np.sqrt(np.mean(((a - b)[ok] / b[ok]) ** 2)))

        for name, other in (("target", target), ("truth", tv)):
            e = np.abs(val - other)[ok]
            within[name].append(e <= sd[ok])
            within[f"{name}_2sd"].append(e <= 2 * sd[ok])
        rows.append({"view": v, "light": l, "demosaic": rel(demosaiced, target), "rest": rel(val, demosaiced),
                     "definition": rel(target, tv), "within_target": float(np.mean(within["target"][-1])),
                     "within_truth": float(np.mean(within["truth"][-1]))})
    total = {k: float(np.mean(np.concatenate(a))) if a else None for k, a in within.items()}
    return {"images": rows, "coverage": total}


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    images = [tuple(int(x) for x in a.split(",")) for a in argv[1:]]
    out = split(Path(argv[0]), images)
    for r in out["images"]:
        print(f"view {r['view']} light {r['light']}: demosaic {r['demosaic']:.4f}  rest {r['rest']:.4f}  "
              f"definition {r['definition']:.4f}  within 1 sd: of the target {r['within_target']:.3f}, "
              f"of the truth {r['within_truth']:.3f}")
    c = out["coverage"]
    print(f"all: within 1 (2) sd of the target {c['target']:.3f} ({c['target_2sd']:.3f}), "
          f"of the truth {c['truth']:.3f} ({c['truth_2sd']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
