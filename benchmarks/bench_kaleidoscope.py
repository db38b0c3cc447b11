"""NewYork03's one kaleidoscope image (btfrig.sim.kaleidoscope) against the 22 virtual views
rendered as whole images, per light, CPU seconds (``time.process_time``).

    uv run python -m benchmarks --only kaleidoscope

Figures: the regions (every pixel traced through the tube's facets, rig/kaleidoscope.py) once per
camera; the one image per further light (each view shaded over its region's box only, the
geometry of the views made once) against the 22 whole virtual images per light with their
geometry made once too (what a camera array of 22 renders).
"""

from __future__ import annotations

import time
from pathlib import Path

from benchmarks import Figure, timed

ROOT = Path(__file__).resolve().parents[1]
SIDE = {"tiny": 160, "quick": 240, "default": 400, "full": 1024}


def run(size: str = "default", repeats: int = 3) -> list[Figure]:
    from btfrig.core.directions import Direction
    from btfrig.rig.chain import mirror_viewpoints
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.kaleidoscope import kaleidoscope_regions
    from btfrig.sim.kaleidoscope import KaleidoscopeCamera
    from btfrig.sim.render import CameraPose, SceneRenderer
    from btfrig.sim.scene import Scene

    n = SIDE.get(size, SIDE["default"])
    d = load_rig_config(ROOT / "configs" / "seed" / "newyork03-rig.toml").chain.camera_arrays[0].directions
    scene = Scene.model_validate({"name": "kaleidoscope", "camera": {"resolution": [n, n], "focal_px": 2.5 * n},
                                  "sample": {"material": {"diffuse": {"kind": "blobs", "scale_mm": 12.0},
                                                          "specular": 0.2}}})
    light = [(Direction(30.0, 40.0), 1.0)]
    seqs = [s for _, s in mirror_viewpoints(d.camera_mm, d.mirrors, d.max_bounces, d.max_theta_deg)]
    K = scene.camera.K_sensor()
    img, t_regions = timed(lambda: kaleidoscope_regions(d.camera_mm, d.mirrors, d.max_bounces, seqs, K, (n, n)),
                           repeats, clock=time.process_time)
    cam = KaleidoscopeCamera(scene, d, supersample=2)
    cam.radiance(light)                                        # the views' geometry, once
    _, t_one = timed(lambda: cam.radiance(light), repeats, clock=time.process_time)
    whole = []
    for k, vc in enumerate(cam.image.views):
        r = SceneRenderer(cam.camera_scene(vc.flipped, None), 2, maps=cam.maps)
        whole.append((r, r.geometry(CameraPose(R=vc.pose_R, C=vc.C))))
    _, t_whole = timed(lambda: [r.radiance(g, light) for r, g in whole], repeats, clock=time.process_time)
    share = float((img.labels >= 0).mean())
    return [Figure("kaleidoscope.regions", f"{n} x {n} px, 22 views, 3 facets", t_regions,
                   extra={"views_seen": int((img.pixels() > 0).sum()), "pixel_share": round(share, 3)}),
            Figure("kaleidoscope.one_image_per_light", f"{n} x {n} px, 2 x 2 supersampling, 22 views on "
                   f"{100 * share:.0f} % of the pixels", t_one,
                   peer="the 22 virtual views rendered as whole images", peer_times=t_whole)]


if __name__ == "__main__":
    for f in run():
        print(f.name, f"{f.median:.3f} s", f"peer {f.peer_median:.3f} s x{f.ratio:.1f}" if f.peer_times else "")
