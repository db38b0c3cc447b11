"""Ground truth for a simulated scan, written next to it in ``truth/``.

``truth/btf.zarr``  the exact BTF for the scan's nominal directions, in the sample frame, laid out
                    like the measured ``btf.zarr``, in the HDR images' units (full-scale fraction
                    per second): texel value = mean over the texel's square of
                    I cos(theta_i) (rho_d + specular lobe) x dn_per_radiance_s / (white - black),
                    evaluated for the nominal (distant, orthographic) view and light directions.
``truth/truth.json`` the true camera model, the true camera pose per view, the true light
                    directions and intensities, and the HDR unit.

A measured BTF differs from this truth by everything the rig and the pipeline do: perspective (the
view direction varies over the sample), sensor noise, demosaicing, registration.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from btfrig.btfzarr import write_btf
from rig.base import Direction
from sim.render import AlbedoMaps, brdf_cos, camera_pose
from sim.scene import Scene


def hdr_unit_scale(scene: Scene) -> float:
    s = scene.sensor
    return s.dn_per_radiance_s / (s.white_level - s.black_level)


def truth_btf(scene: Scene, views: list[Direction], lights: list[Direction], resolution_px: int,
              maps: AlbedoMaps | None = None) -> np.ndarray:
    maps = maps or AlbedoMaps(scene)
    sx, sy = scene.sample.size_mm
    n_x = resolution_px
    n_y = int(round(sy / (sx / n_x)))
    albedo = cv2.resize(maps.sample_rgb, (n_x, n_y), interpolation=cv2.INTER_AREA).astype(np.float64)
    ones = np.ones((n_y, n_x), np.float64)
    out = np.empty((len(views), len(lights), n_y, n_x, 3), np.float32)
    k = scene.lights.intensity * hdr_unit_scale(scene)
    for vi, v in enumerate(views):
        vv = np.broadcast_to(v.unit(), (n_y, n_x, 3))
        for li, l in enumerate(lights):
            ll = np.broadcast_to(l.unit(), (n_y, n_x, 3))
            out[vi, li] = (k * brdf_cos(scene, albedo, ones, ll, vv)).astype(np.float32)
    return out


def write_truth(root: Path, scene: Scene, views: list[Direction], lights: list[Direction],
                resolution_px: int, dtype: str = "float32") -> Path:
    tdir = Path(root) / "truth"
    tdir.mkdir(parents=True, exist_ok=True)
    btf = truth_btf(scene, views, lights, resolution_px)
    vd = np.array([[d.theta_deg, d.phi_deg] for d in views])
    ld = np.array([[d.theta_deg, d.phi_deg] for d in lights])
    pitch = scene.sample.size_mm[0] / resolution_px
    write_btf(tdir / "btf.zarr", btf, vd, ld, pitch, dtype=dtype, attrs={"truth": True, "scene": scene.name})
    doc = {
        "scene": scene.model_dump(mode="json"),
        "camera": {"K": scene.camera.K().tolist(), "dist": list(scene.camera.distortion),
                   "resolution": list(scene.camera.resolution)},
        "poses": [camera_pose(v, scene.camera.distance_mm).as_dict() for v in views],
        "view_dirs": vd.tolist(),
        "light_dirs": ld.tolist(),
        "light_intensity": [scene.lights.intensity] * len(lights),
        "hdr_unit_per_radiance": hdr_unit_scale(scene),
    }
    (tdir / "truth.json").write_text(json.dumps(doc, indent=2) + "\n")
    return tdir
