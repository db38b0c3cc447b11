"""Accuracy of a simulated scan's rectification against the simulator's truth, image by image.

Registration error of an image: the sample plane is covered by a grid of points (``grid`` x ``grid``
over the rectified sample region); each point is mapped to camera pixels twice, through the true
camera (``truth/truth.json``: its intrinsics and distortion, the pose the image was really taken
with) and through the mapping the rectifier used (``btf.zarr``: its camera model and the image's
registration). The error is the distance between the two, in camera pixels: RMS and max per image.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from btfrig.formats.scan import ScanFolder, ScanFolderError
from btfrig.rectify.scan import used_mapping


def sample_grid(sample_size_mm: tuple[float, float], n: int = 9) -> np.ndarray:
    """(n*n, 2) board points (mm) evenly covering the sample region, edges included."""
    w, h = sample_size_mm
    xs = np.linspace(-w / 2, w / 2, n)
    ys = np.linspace(-h / 2, h / 2, n)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def load_truth(folder: ScanFolder) -> dict:
    from btfrig.core.io import FileFormatError, parse_json, read_inside

    p = folder.root / "truth" / "truth.json"
    try:
        doc = parse_json(read_inside(folder.root, "truth/truth.json", 1 << 30, f"the scan folder {folder.root}"), p)
    except (FileNotFoundError, NotADirectoryError):
        raise ScanFolderError(f"{p}: no truth (a simulated scan writes it at the end of `btfrig scan`)") from None
    except FileFormatError as exc:
        raise ScanFolderError(str(exc)) from None
    if not isinstance(doc, dict):
        raise ScanFolderError(f"{p}: must be a JSON object")
    return doc


def true_pixels(truth: dict, pose: dict, pts_mm: np.ndarray) -> np.ndarray:
    """Camera pixels of board points (N, 2) under the true camera and a true pose."""
    cam = truth["camera"]
    R = np.asarray(pose["R"], float)
    t = np.asarray(pose["t_mm"], float)
    p3 = np.concatenate([pts_mm, np.zeros((len(pts_mm), 1))], axis=1)
    rvec, _ = cv2.Rodrigues(R)
    dist = np.asarray(cam["dist"], float) if cam["dist"] else None
    uv, _ = cv2.projectPoints(p3, rvec, t, np.asarray(cam["K"], float), dist)
    return uv.reshape(-1, 2)


def registration_errors(folder: ScanFolder, btf_path: Path | None = None, grid: int = 9) -> list[dict]:
    """Per rectified image: ``view_index``, ``light_index``, ``rms_px``, ``max_px`` (true vs used
    mapping of a grid over the sample, camera pixels)."""
    truth = load_truth(folder)
    from btfrig.formats.btfzarr import open_store

    root = open_store(btf_path or folder.btf_path)
    man = folder.manifest()
    pts = sample_grid(tuple(man.sample_size_mm), grid)
    measured = np.asarray(root["measured"][...], bool)
    out = []
    for rec in truth["image_poses"]:
        v, l = rec["view_index"], rec["light_index"]
        if not measured[v, l]:
            continue
        d = np.linalg.norm(used_mapping(root, v, l, pts) - true_pixels(truth, rec["pose"], pts), axis=1)
        out.append({"view_index": v, "light_index": l, "rms_px": float(np.sqrt(np.mean(d ** 2))),
                    "max_px": float(d.max())})
    return out


def mae_against_truth(data, truth_path: Path, white: float) -> np.ndarray:
    """Per view, the mean Delta E*_ab of a measured cube (:class:`BTFData`) against a truth cube
    over the texels measured, valid and present in the truth ([FH09] Fig. 10), NaN for a view with
    none."""
    from btfrig.formats.btfzarr import open_btf
    from btfrig.models.metrics import mae_lab

    truth = open_btf(truth_path, allow_sparse=True)
    ok = np.ones(data.btf.shape[:4], bool) if data.valid is None else np.asarray(data.valid, bool).copy()
    if data.measured is not None:
        ok &= np.asarray(data.measured, bool)[:, :, None, None]
    ok &= np.isfinite(truth.btf).all(axis=-1) & np.isfinite(data.btf).all(axis=-1)
    out = np.full(data.btf.shape[0], np.nan)
    for v in range(data.btf.shape[0]):
        if ok[v].any():
            out[v] = mae_lab(np.nan_to_num(truth.btf[v]), np.nan_to_num(data.btf[v]), white, valid=ok[v])
    return out


#: A calibrated uncertainty puts this share of the errors within one standard deviation (a normal
#: error: 0.683); the coverage check accepts [0.60, 0.76].
COVERAGE_RANGE = (0.60, 0.76)
#: The 68.3 % quantile of chi^2 with 2 degrees of freedom (a 2-D error within its "one sd" ellipse).
CHI2_2_683 = 2.2958


def _wrapped_arc_deg(est: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(theta error, azimuth error as an arc, sin(theta) dphi) in degrees between (..., 3) unit
    vectors, on the tangent axes at the estimate (as the standard deviations are reported)."""
    from btfrig.rectify.uncertainty import tangent_axes

    e_t, e_p = tangent_axes(est)
    d = true - est
    return np.degrees(np.einsum("...i,...i->...", d, e_t)), np.degrees(np.einsum("...i,...i->...", d, e_p))


def uncertainty_coverage(folder: ScanFolder, btf_path: Path | None = None, stride: int = 1) -> dict:
    """How well ``btf.zarr``'s per-texel standard deviations describe its errors against the
    simulator's truth: for the reflectance (each channel against ``truth/btf_texel_dirs.zarr``, the
    exact BTF at the directions each texel was really measured at) and for the view and light
    directions (each texel's against the true camera centre and the true LED seen from it), the
    share of the texels whose error is within one standard deviation (``coverage``; 0.683 for a
    normal error of that standard deviation), with the median standard deviation and error, and
    the share within two (0.954). Texels measured, valid and finite in both.

    Parameters
    ----------
    folder : ScanFolder
        A simulated, rectified scan with its truth.
    btf_path : Path, optional
        The cube (default the folder's ``btf.zarr``).
    stride : int
        Every stride-th texel along each axis.

    Returns
    -------
    dict
        ``{"reflectance": {...}, "view_theta": {...}, "view_azimuth": {...}, "light_theta": {...},
        "light_azimuth": {...}, "range": [0.60, 0.76]}``, each ``{coverage, coverage_2sd, n,
        median_sd, median_abs_error}``.
    """
    from btfrig.core.directions import dirs_to_vectors
    from btfrig.formats.btfzarr import BTFFormatError, directions_at_texels, open_btf, open_store, texel_grid

    truth = load_truth(folder)
    root = open_store(btf_path or folder.btf_path)
    if "btf_sd" not in root:
        raise BTFFormatError(f"{btf_path or folder.btf_path}: no per-texel uncertainty ('btf_sd'): rectified by an "
                             "older btfrig; rectify the scan again")
    tpath = folder.root / "truth" / "btf_texel_dirs.zarr"
    ref = open_btf(tpath, allow_sparse=True)
    attrs = dict(root.attrs)
    size = tuple(attrs["sample_size_mm"])
    n_x = int(root["btf"].shape[3])
    grid, _ = texel_grid(size, n_x, 1)
    X = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)[::stride, ::stride]
    measured = np.asarray(root["measured"][...], bool)
    model = truth.get("light_model")
    acc = {k: ([], []) for k in ("reflectance", "view_theta", "view_azimuth", "light_theta", "light_azimuth")}
    state = np.asarray(root["state"][...], int)
    by_state: dict[int, tuple[float, float]] = {}
    for rec in truth["image_poses"]:
        v, l = int(rec["view_index"]), int(rec["light_index"])
        if not measured[v, l] or not rec.get("true_lights"):
            continue
        sl = (v, l, slice(None, None, stride), slice(None, None, stride))
        val = np.asarray(root["btf"][sl], np.float64)
        sd = np.asarray(root["btf_sd"][sl], np.float64)
        ok = np.asarray(root["valid"][sl], bool)
        tv = np.asarray(ref.btf[sl], np.float64)
        good = ok[..., None] & np.isfinite(val) & np.isfinite(sd) & np.isfinite(tv) & (sd > 0)
        acc["reflectance"][0].append((val - tv)[good])
        acc["reflectance"][1].append(sd[good])
        rt = np.asarray(root["camera_pose_rt"][v, l], float)
        lp = np.asarray(root["light_position"][v, l], float)
        ev, el = directions_at_texels(rt, lp, size, n_x, angles=False, stride=stride)
        C = np.asarray(rec["pose"]["center_mm"], float)
        tvv = C - X
        tvv /= np.linalg.norm(tvv, axis=-1, keepdims=True)
        th, ph = rec["true_lights"][0][:2]
        u = dirs_to_vectors(np.array([th, ph], float))
        if isinstance(model, dict):
            tl = float(model["distance_mm"]) * u - X
            tl /= np.linalg.norm(tl, axis=-1, keepdims=True)
        else:
            tl = np.broadcast_to(u, X.shape)
        for name, est, true, arr in (("view", ev, tvv, "view_dir_sd_deg"), ("light", el, tl, "light_dir_sd_deg")):
            s = np.asarray(root[arr][sl], np.float64)
            et, ea = _wrapped_arc_deg(est, true)
            fin = np.isfinite(s).all(axis=-1) & (s > 0).all(axis=-1)
            acc[f"{name}_theta"][0].append(et[fin])
            acc[f"{name}_theta"][1].append(s[..., 0][fin])
            acc[f"{name}_azimuth"][0].append(ea[fin])
            acc[f"{name}_azimuth"][1].append(s[..., 1][fin])
            if name == "view" and int(state[v, l]) not in by_state:
                # one realisation per state: the camera centre's direction error at the sample's
                # centre, whitened by its 2-D covariance (a chi^2 of 2 degrees of freedom)
                from btfrig.rectify.uncertainty import view_direction_cov

                cov_rt = np.asarray(root["camera_pose_cov"][v, l], float)
                if np.all(np.isfinite(cov_rt)):
                    i, j = et.shape[0] // 2, et.shape[1] // 2
                    u, cu = view_direction_cov(rt, cov_rt, X[i, j])
                    d = true[i, j] - est[i, j]
                    by_state[int(state[v, l])] = float(d @ np.linalg.pinv(cu, rcond=1e-9, hermitian=True) @ d)
    out: dict = {"range": list(COVERAGE_RANGE)}
    # a joint state's images share one pose, so its texels' view errors are one realisation: the
    # share of the states whose whitened error is within the 68.3 % ellipse (chi^2_2 <= 2.296)
    z2 = np.array(list(by_state.values()))
    out["view_states"] = {"n": int(len(z2)), "coverage": float(np.mean(z2 <= CHI2_2_683)) if len(z2) else None,
                          "mahalanobis": np.sqrt(z2).round(3).tolist()}
    for k, (errs, sds) in acc.items():
        e = np.abs(np.concatenate(errs)) if errs else np.zeros(0)
        s = np.concatenate(sds) if sds else np.zeros(0)
        if e.size == 0:
            out[k] = {"coverage": None, "coverage_2sd": None, "n": 0, "median_sd": None, "median_abs_error": None}
            continue
        out[k] = {"coverage": float(np.mean(e <= s)), "coverage_2sd": float(np.mean(e <= 2 * s)), "n": int(e.size),
                  "median_sd": float(np.median(s)), "median_abs_error": float(np.median(e))}
    return out


#: LibRaw's bilinear demosaic as kernels over a channel's masked samples (red and blue, green).
_DEMOSAIC_KERNELS = {0: np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float32) / 4,
                     1: np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], np.float32) / 4}


def camera_target_split(folder: ScanFolder, images: list[tuple[int, int]]) -> dict:
    """Where a simulated scan's reflectance error comes from, image by image, and how well the
    stored ``btf_sd`` covers it (docs/formats.md). Each image ``(view, light)`` is rendered again at
    its true pose through the true camera with nothing of the measurement in it (no noise,
    vignetting or saturation; full-colour pixels), rectified with the true camera and put on the
    reflectance scale with the true light: the *camera's own target*. Per image, RMS relative
    differences over the valid texels: ``demosaic`` (that image through an RGGB mosaic and a
    bilinear demosaic, against it), ``rest`` (the measured cube against the demosaiced target:
    noise, calibration, registration), ``definition`` (the target against the truth,
    ``truth/btf_texel_dirs.zarr``); and the share of texels within one sd of the target and of the
    truth. Returns ``{"images": [...], "coverage": {"target", "target_2sd", "truth", "truth_2sd"}}``.
    """
    from btfrig.calibration.camera import CameraModel
    from btfrig.core.directions import Direction
    from btfrig.formats.btfzarr import open_btf, open_store
    from btfrig.rectify.warp import apply_map, texel_map
    from btfrig.runtime import scan_manifest
    from btfrig.sim import truth as st
    from btfrig.sim.render import CameraPose, SceneRenderer
    from btfrig.sim.sensor import cfa_index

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
            dem[..., c] = cv2.filter2D(img[..., c] * (cfa == c), -1, _DEMOSAIC_KERNELS[int(c == 1)], borderType=cv2.BORDER_REFLECT)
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
