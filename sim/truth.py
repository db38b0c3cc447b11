"""Ground truth for a simulated scan, written next to it in ``truth/``.

``truth/btf.zarr``  the exact BTF for the scan's nominal directions, in the sample frame, laid out
                    like the measured ``btf.zarr``, on the reflectance scale (``units =
                    "reflectance"``): texel value = mean over the texel's square of the radiance
                    the ideal orthographic camera at the nominal view direction sees through that
                    square of the reference plane z = 0 under the nominal distant light, relative
                    to the radiance of a perfect diffuse white in that plane under the same light
                    (i.e. divided by the light's intensity and cos(theta_i)). The same shading code as the
                    camera renders (sim/render.py ``shade``), with the scene's material effects
                    (``specular``, ``masking``, ``shadows``, ``interreflection``) and none of
                    the rig's or the camera's (no light falloff, lens, vignetting, noise, blur,
                    positioning error). For a relief with ``masking`` the orthographic camera is
                    rasterised with the same pyrender machinery (sim/gl.py).
``truth/btf_texel_dirs.zarr`` the same at the directions each texel of each captured image was
                    really measured at (:func:`texel_dirs_truth_btf`: the true camera centre and the
                    lit LED seen from the texel): what the measured cube is to be compared with,
                    like with like; NaN (``measured`` false) for images not captured.
``truth/truth.json`` the true camera model (intrinsics, distortion, vignetting), the true state of
                    every capture (``true_captures``, from ``truth/captures.jsonl``: joints, camera
                    pose, lit LEDs, blur) and, per HDR image, the camera pose it was taken with
                    (``image_poses``: on a device rig the turntable turns between the lights of one
                    view, so the images of a view need not share a pose), the nominal pose per view
                    (``nominal_poses``: the view direction with the nominal camera roll), the light
                    directions and intensities (LED distance and cone), the HDR unit.

A measured BTF differs from ``btf.zarr`` by everything the rig and the pipeline do: perspective (the
view direction varies over the sample: +-3.8 degrees for a 40 mm sample 300 mm away), sensor
noise, demosaicing, registration; from ``btf_texel_dirs.zarr`` by all but the perspective.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
from btfrig.sim.render import AlbedoMaps, ViewGeometry, brdf_cos, camera_pose, shade
from btfrig.sim.scene import Scene

from btfrig.core.directions import Direction
from btfrig.formats.btfzarr import seal_btf, write_btf

TRUTH_OVERSAMPLE = 4


def hdr_unit_scale(scene: Scene) -> float:
    s = scene.sensor
    return s.dn_per_radiance_s * s.gain / (s.white_level - s.black_level)


def _simple(scene: Scene, maps: AlbedoMaps) -> bool:
    """Flat, uniform specular and roughness: the texel mean is the shading of the mean albedo."""
    return (not maps.relief and maps.spec_map is None and maps.rough_map is None and not scene.has("shadows")
            and maps.measured is None)


def truth_oversample(scene: Scene, maps: AlbedoMaps, resolution_px: int) -> int:
    """Samples per texel side: at least TRUTH_OVERSAMPLE, and fine enough (<= 2 relief or map
    samples apart) that the texel mean is an area mean, not an aliased point sample."""
    texel = scene.sample.size_mm[0] / resolution_px
    fine = 2 * (maps.height.pitch_mm if maps.relief else 0.1)
    return int(min(max(TRUTH_OVERSAMPLE, np.ceil(texel / fine)), 32))


def _texel_points(scene: Scene, resolution_px: int, o: int) -> np.ndarray:
    from btfrig.formats.btfzarr import texel_grid

    grid, _ = texel_grid(tuple(scene.sample.size_mm), resolution_px, o)
    return grid


def truth_geometry(scene: Scene, maps: AlbedoMaps, view: Direction, q: np.ndarray, o: int, raster=None
                   ) -> ViewGeometry:
    """What the ideal orthographic camera along ``view`` sees through the reference-plane points
    ``q`` (..., 2), as a :class:`ViewGeometry` with ``supersample = o``."""
    v = view.unit()
    p3 = np.concatenate([q, np.zeros(q.shape[:-1] + (1,))], axis=-1)
    if maps.relief and scene.has("masking"):
        sx, sy = scene.sample.size_mm
        ov = raster.ortho_depth(v, float(np.ptp(q[..., 0])) / q.shape[1] / 2,
                                extent_mm=max(sx, sy) / 2 + 2 * float(maps.height.z.max()) + 1.0)
        col, row, zq = ov.project(p3)
        d = ov.sample(col, row)
        p3 = p3 + (zq - d)[..., None] * v
    elif maps.relief:
        p3[..., 2] = maps.height.height_at(q)
    pts = p3[..., :2]
    albedo, mask = maps.lookup(pts)
    shape = q.shape[:-1]
    g = ViewGeometry(None, pts, albedo.astype(np.float32), mask.astype(np.float32),
                     np.broadcast_to(v.astype(np.float32), shape + (3,)).copy(), np.ones(shape, bool), o)
    g.points3 = p3
    g.normals = maps.height.normal_at(pts) if maps.relief else None
    g.spec = maps.lookup_scalar("spec", pts)
    g.rough = maps.lookup_scalar("rough", pts)
    g.maps = maps
    g.raster = raster
    return g


def truth_btf(scene: Scene, views: list[Direction], lights: list[Direction], resolution_px: int,
              maps: AlbedoMaps | None = None, raster=None) -> np.ndarray:
    """(n_views, n_lights, n_y, n_x, 3) float32 ground-truth BTF (see the module docstring)."""
    maps = maps or AlbedoMaps(scene)
    sx, sy = scene.sample.size_mm
    n_x = resolution_px
    n_y = int(round(sy / (sx / n_x)))
    out = np.empty((len(views), len(lights), n_y, n_x, 3), np.float32)
    unit = hdr_unit_scale(scene)
    if _simple(scene, maps):
        albedo = cv2.resize(maps.sample_rgb, (n_x, n_y), interpolation=cv2.INTER_AREA).astype(np.float64)
        ones = np.ones((n_y, n_x), np.float64)
        k = scene.lights.intensity * unit
        for vi, v in enumerate(views):
            vv = np.broadcast_to(v.unit(), (n_y, n_x, 3))
            for li, l in enumerate(lights):
                ll = np.broadcast_to(l.unit(), (n_y, n_x, 3))
                out[vi, li] = (k * brdf_cos(scene, albedo, ones, ll, vv)).astype(np.float32)
        return out
    if scene.geometric and raster is None:
        from btfrig.sim.gl import Rasterizer

        raster = Rasterizer(scene, maps.height)
    o = truth_oversample(scene, maps, resolution_px)
    q = _texel_points(scene, resolution_px, o)
    for vi, v in enumerate(views):
        g = truth_geometry(scene, maps, v, q, o, raster)
        for li, l in enumerate(lights):
            out[vi, li] = shade(scene, g, l, 1.0, falloff=False) * np.float32(unit)
    return out


#: Bytes of the simulator's capture records read.
MAX_CAPTURES_BYTES = 1 << 30


def _captures(tdir: Path) -> list[dict]:
    """The simulator's record of every capture (``truth/captures.jsonl``), read with the checked
    open; a torn last line (a power cut) and a line that is not a capture record are skipped."""
    from btfrig.core.io import read_inside

    try:
        data = read_inside(tdir, "captures.jsonl", MAX_CAPTURES_BYTES, f"the scan's truth {tdir}")
    except (FileNotFoundError, NotADirectoryError):
        return []
    recs = {}
    for line in data.splitlines():
        try:
            r = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue   # a torn last line after a power cut
        if isinstance(r, dict) and isinstance(r.get("file"), str):
            recs[r["file"]] = r     # a recapture replaces the earlier record
    return [recs[k] for k in sorted(recs)]


_RAW_NAME = re.compile(r"v(\d+)_l(\d+)(?:_s(\d+))?_e(\d+)\.dng$")


def image_poses(captures: list[dict]) -> list[dict]:
    """Per HDR image (view index, light index; and scale index in a scan with a scale dimension),
    the true state of its bracket's first exposure (the camera does not move within a bracket),
    sorted by image."""
    first: dict[tuple[int, int, int], tuple[int, dict]] = {}
    for r in captures:
        m = _RAW_NAME.search(r.get("file", ""))
        if not m or "pose" not in r:
            continue
        key, e = (int(m[1]), int(m[2]), -1 if m[3] is None else int(m[3])), int(m[4])
        if key not in first or e < first[key][0]:
            first[key] = (e, r)
    out = []
    for (v, l, k), (_, r) in sorted(first.items(), key=lambda kv: (kv[0][2], kv[0][0], kv[0][1])):
        out.append({"view_index": v, "light_index": l, **({"scale_index": k} if k >= 0 else {}), "pose": r["pose"],
                    "true_view": r.get("true_view"), "true_lights": r.get("true_lights"),
                    "true_joints": r.get("true_joints")})
    return out


def write_truth(root: Path, scene: Scene, views: list[Direction], lights: list[Direction],
                resolution_px: int, dtype: str = "float32", with_btf: bool = True) -> Path:
    """Write ``truth/`` for a scan folder; without ``with_btf`` only ``truth.json`` (the camera
    and the true state of every capture: all that registration errors need)."""
    tdir = Path(root) / "truth"
    tdir.mkdir(parents=True, exist_ok=True)
    vd = np.array([[d.theta_deg, d.phi_deg] for d in views])
    ld = np.array([[d.theta_deg, d.phi_deg] for d in lights])
    pitch = scene.sample.size_mm[0] / resolution_px
    if with_btf:
        btf = truth_btf(scene, views, lights, resolution_px)
        # on the reflectance scale: relative to a perfect diffuse white in the reference plane under
        # the same (ideal, distant) light, i.e. divided by intensity x HDR unit x cos(theta_i)
        cos_i = np.cos(np.radians(ld[:, 0]))
        white = scene.lights.intensity * hdr_unit_scale(scene) * np.where(cos_i > 1e-6, cos_i, np.inf)
        btf = (btf / white[None, :, None, None, None]).astype(np.float32)
        write_btf(tdir / "btf.zarr", btf, vd, ld, pitch, dtype=dtype,
                  attrs={"truth": True, "scene": scene.name, "units": "reflectance"})
    cam = scene.camera
    captures = _captures(tdir)
    poses = image_poses(captures)
    # the cube at each texel's own directions: of a scan without scales (with scales the nominal
    # cube above is every scale's truth: the rectified grid is the sample's at every distance)
    if poses and with_btf and not any("scale_index" in p for p in poses):
        # on the same reflectance scale as btf.zarr (and as a calibrated measurement)
        # each image relative to a perfect diffuse white under its own true light: divided by the
        # true incidence cosine at each texel (the nominal one would put an LED mounted 0.4 deg
        # off its place 1.2 % off at 60 deg, as the calibrated measurement is not)
        texel = texel_dirs_truth_btf(scene, poses, len(views), len(lights), resolution_px, reflectance=True)
        measured = np.isfinite(texel).all(axis=(2, 3, 4))
        texel[~measured] = np.nan                      # an image not captured (a sparse scan)
        write_btf(tdir / "btf_texel_dirs.zarr", texel, vd, ld, pitch, dtype=dtype,
                  attrs={"truth": True, "scene": scene.name, "units": "reflectance",
                         "at": "each texel's true view and light directions"})
        import zarr

        grp = zarr.open_group(str(tdir / "btf_texel_dirs.zarr"), mode="r+")
        grp.create_array("measured", data=measured)
        seal_btf(tdir / "btf_texel_dirs.zarr")
    doc = {
        "scene": scene.model_dump(mode="json"),
        "effects": list(scene.effects),
        "camera": {"K": cam.K().tolist(),
                   "dist": list(cam.distortion) if scene.has("lens_distortion") else [],
                   "distortion_model": cam.distortion_model,
                   "resolution": list(cam.image_size),
                   "vignetting": ({"cos4": cam.vignetting_cos4, "poly": list(cam.vignetting_poly)}
                                  if scene.has("vignetting") else None)},
        "nominal_poses": [camera_pose(v, cam.distance_mm).as_dict() for v in views],
        "image_poses": poses,
        "pose_convention": "x_cam = R x_sample + t (mm); camera x right, y down, z forward",
        "view_dirs": vd.tolist(),
        "light_dirs": ld.tolist(),
        "light_intensity": [scene.lights.intensity] * len(lights),
        "light_model": ({"distance_mm": scene.lights.distance_mm,
                         "cone_half_angle_deg": scene.lights.cone_half_angle_deg}
                        if scene.has("light_falloff") else "distant"),
        "hdr_unit_per_radiance": hdr_unit_scale(scene),
        "true_captures": captures,
    }
    (tdir / "truth.json").write_text(json.dumps(doc, indent=2) + "\n")
    return tdir

def texel_dirs_truth_btf(scene: Scene, poses: list[dict], n_views: int, n_lights: int, resolution_px: int,
                         maps: AlbedoMaps | None = None, raster=None, reflectance: bool = False) -> np.ndarray:
    """(n_views, n_lights, n_y, n_x, 3) float32: the exact BTF at the directions every texel of
    every captured image was really measured at (NaN for images not in ``poses``). With
    ``reflectance``: on the reflectance scale, each texel divided by the light's intensity, the HDR
    unit and the true incidence cosine on the reference plane at the texel's centre (its own
    light's, not the nominal direction's: the scale a calibrated measurement is on).

    ``poses``: :func:`image_poses` records. A texel's view direction is the true camera centre seen
    from the texel's points, its light direction the lit LED seen from them (a point at
    ``lights.distance_mm`` with ``light_falloff``, else the distant direction); otherwise as
    :func:`truth_btf` (same shading, material effects only, orthographic texel means). For a relief
    the visibility (``masking``) and the shadow test use the image's central directions; the
    shading uses each point's own."""
    maps = maps or AlbedoMaps(scene)
    sx, sy = scene.sample.size_mm
    n_x = resolution_px
    n_y = int(round(sy / (sx / n_x)))
    out = np.full((n_views, n_lights, n_y, n_x, 3), np.nan, np.float32)
    unit = hdr_unit_scale(scene)
    point_led = scene.has("light_falloff")
    simple = _simple(scene, maps)
    if simple:
        o = 1
        q = _texel_points(scene, resolution_px, 1)
        albedo = cv2.resize(maps.sample_rgb, (n_x, n_y), interpolation=cv2.INTER_AREA).astype(np.float64)
        ones = np.ones((n_y, n_x), np.float64)
    else:
        if scene.geometric and raster is None:
            from btfrig.sim.gl import Rasterizer

            raster = Rasterizer(scene, maps.height)
        o = truth_oversample(scene, maps, resolution_px)
        q = _texel_points(scene, resolution_px, o)
    q0 = _texel_points(scene, resolution_px, 1)
    geoms: dict = {}
    for rec in poses:
        v, l = int(rec["view_index"]), int(rec["light_index"])
        if v >= n_views or l >= n_lights or not rec.get("true_lights"):
            continue
        C = np.asarray(rec["pose"]["center_mm"], float)
        th, ph, level = rec["true_lights"][0][:3]
        ldir = Direction(float(th), float(ph))
        if simple:
            X = np.concatenate([q, np.zeros(q.shape[:-1] + (1,))], axis=-1)
        else:
            key = tuple(np.round(C, 6))
            if key not in geoms:
                if len(geoms) > 4:
                    geoms.clear()
                g = truth_geometry(scene, maps, Direction.from_unit(C), q, o, raster)
                vv = C - g.points3
                g.view_vec = (vv / np.linalg.norm(vv, axis=-1, keepdims=True)).astype(np.float32)
                geoms[key] = g
            g = geoms[key]
            X = g.points3
        if point_led:
            lv = float(scene.lights.distance_mm) * ldir.unit() - X
            lv /= np.linalg.norm(lv, axis=-1, keepdims=True)
        else:
            lv = np.broadcast_to(ldir.unit(), X.shape)
        if simple:
            vv = C - X
            vv /= np.linalg.norm(vv, axis=-1, keepdims=True)
            k = scene.lights.intensity * float(level) * unit
            val = k * brdf_cos(scene, albedo, ones, lv, vv)
        else:
            val = shade(scene, g, ldir, float(level), falloff=False,
                        light_vectors=lv.astype(np.float32)) * np.float32(unit)
        if reflectance:
            val = val / (scene.lights.intensity * unit * _incidence_cos(scene, ldir, q0))[..., None]
        out[v, l] = np.asarray(val, np.float32)
    return out


def _incidence_cos(scene: Scene, light: Direction, centres: np.ndarray) -> np.ndarray:
    """(n_y, n_x) cosine of the incidence on the reference plane z = 0 at texel ``centres``
    (n_y, n_x, 2 or 3) of a light along ``light`` (a point at ``lights.distance_mm`` with
    ``light_falloff``, else distant); zero or grazing incidence is an error (no reflectance scale)."""
    u = light.unit()
    if scene.has("light_falloff"):
        X = np.concatenate([centres[..., :2], np.zeros(centres.shape[:-1] + (1,))], axis=-1)
        d = float(scene.lights.distance_mm) * u - X
        c = d[..., 2] / np.linalg.norm(d, axis=-1)
    else:
        c = np.full(centres.shape[:-1], u[2])
    if not np.all(c > 1e-6):
        raise ValueError(f"light ({light.theta_deg:.2f}, {light.phi_deg:.2f}) deg: grazing or below the sample plane, "
                         "no reflectance scale")
    return c
