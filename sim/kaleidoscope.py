"""The real camera of a kaleidoscope in the simulator: ONE image, each virtual view in its region.

A kaleidoscope rig's chain (``sampling = "mirrors"`` with bounded facets, e.g. NewYork03) has one
real camera looking down a tube of planar mirror facets. :func:`btfrig.rig.kaleidoscope.
kaleidoscope_regions` labels every pixel of that camera with the virtual view it shows (the
sequence of facets its ray is reflected by); this camera renders, for every view, its virtual
camera (the real camera reflected in those facets, the real intrinsics and lens) over the
bounding box of its region only (the scene's camera read out at that box: ``camera.roi``), and
pastes the region's pixels into the one image. A view seen after an odd number of reflections is
a mirror image: it is rendered as the proper camera with its x axis reversed (principal point
and the tangential distortion coefficient ``p2`` mirrored) and flipped back left-right. The
sensor effects (noise, saturation) act on the one image, as on a real sensor.

The real camera is the chain's (``camera_mm``, aimed at the origin, 600 mm for NewYork03), with the
scene camera's sensor, intrinsics, distortion and vignetting (read out whole: no ``roi``, no
``binning``); the scene's ``camera.distance_mm`` does not apply.
"""

from __future__ import annotations

import numpy as np

from btfrig.core.errors import InputError
from btfrig.rig.chain import mirror_viewpoints
from btfrig.rig.kaleidoscope import KaleidoscopeImage, is_kaleidoscope, kaleidoscope_regions
from btfrig.sim.render import CameraPose, SceneRenderer
from btfrig.sim.scene import Intrinsics, Scene

#: the smallest readout region a scene camera takes (CameraSpec: 32 pixels per side)
MIN_READOUT_PX = 32


class KaleidoscopeCamera:
    """``radiance(lights)``: the one image (H, W, 3) of the kaleidoscope's real camera.

    Parameters
    ----------
    scene : Scene
        The sample, the sensor and the real camera's lens (``camera.resolution``, intrinsics,
        distortion, vignetting; ``roi`` and ``binning`` must be unset).
    directions : rig.chain.Directions
        The chain's ``sampling = "mirrors"`` with every mirror's ``outline_mm``.
    supersample : int
    maps : sim.render.AlbedoMaps, optional
        The scene's sample maps, when another renderer has them already.
    """

    def __init__(self, scene: Scene, directions, supersample: int = 2, maps=None):
        cam = scene.camera
        if cam.roi is not None or cam.binning != 1:
            raise InputError(f"scene {scene.name!r}: a kaleidoscope's camera is read out whole (camera.roi and "
                             "camera.binning unset): its image holds every view")
        if not is_kaleidoscope(directions):
            raise InputError("a kaleidoscope needs sampling = 'mirrors' with every mirror's facet outline (outline_mm)")
        self.scene, self.supersample = scene, supersample
        d = directions
        self.sequences = [s for _, s in mirror_viewpoints(d.camera_mm, d.mirrors, d.max_bounces, d.max_theta_deg)]
        W, H = cam.resolution
        self.size = (W, H)
        self.K = cam.K_sensor()
        rays = None
        if scene.has("lens_distortion") and any(cam.distortion):
            from btfrig.sim.render import pixel_rays

            rays = pixel_rays(scene, 1)          # each pixel centre's ray through the lens
        self.image: KaleidoscopeImage = kaleidoscope_regions(d.camera_mm, d.mirrors, d.max_bounces,
                                                             self.sequences, self.K, self.size, rays)
        self.renderer = SceneRenderer(scene, supersample, maps=maps)
        self._views: dict[int, tuple] = {}

    @property
    def maps(self):
        return self.renderer.maps

    def camera_scene(self, flipped: bool, roi) -> Scene:
        """The scene whose camera renders a virtual view: the real camera's sensor intrinsics
        (mirrored left-right when ``flipped``: ``cx' = W - 1 - cx``, ``p2' = -p2``), read out at ``roi``."""
        cam = self.scene.camera
        W, _ = self.size
        K = self.K
        cx = (W - 1) - K[0, 2] if flipped else K[0, 2]
        dist = list(cam.distortion)
        if flipped and len(dist) >= 4:
            # under x -> -x the radial terms and p1 (2 p1 x y in x, p1 (r^2 + 2 y^2) in y) keep, p2
            # (p2 (r^2 + 2 x^2) in x, 2 p2 x y in y) changes sign
            dist[3] = -dist[3]
        upd = {"intrinsics": Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=cx, cy=K[1, 2]), "distortion": tuple(dist),
               "roi": roi}
        return self.scene.model_copy(update={"camera": cam.model_copy(update=upd)})

    def _view(self, k: int):
        """(renderer, geometry, (x0, y0, w, h) in the real image, flipped) of view ``k``'s region's box."""
        got = self._views.get(k)
        if got is not None:
            return got
        box = self.image.bounding_box(k)
        if box is None:
            self._views[k] = None
            return None
        W, H = self.size
        x0, y0, x1, y1 = box
        w, h = max(MIN_READOUT_PX, x1 - x0 + 1), max(MIN_READOUT_PX, y1 - y0 + 1)
        x0, y0 = min(max(0, x0 - (w - (x1 - x0 + 1)) // 2), W - w), min(max(0, y0 - (h - (y1 - y0 + 1)) // 2), H - h)
        vc = self.image.views[k]
        rx0 = W - x0 - w if vc.flipped else x0
        r = SceneRenderer(self.camera_scene(vc.flipped, (rx0, y0, w, h)), self.supersample, maps=self.renderer.maps)
        geom = r.geometry(CameraPose(R=vc.pose_R, C=vc.C))
        self._views[k] = (r, geom, (x0, y0, w, h), vc.flipped)
        return self._views[k]

    def radiance(self, lights) -> np.ndarray:
        """The one image's focal-plane radiance (H, W, 3) under ``lights`` = [(Direction, level)]:
        each view's region from its virtual camera, 0 where no view is (the tube's housing)."""
        W, H = self.size
        out = np.zeros((H, W, 3), np.float32)
        for k in range(len(self.sequences)):
            v = self._view(k)
            if v is None:
                continue
            r, geom, (x0, y0, w, h), flipped = v
            rad = r.radiance(geom, lights)
            if flipped:
                rad = rad[:, ::-1]
            m = self.image.labels[y0:y0 + h, x0:x0 + w] == k
            out[y0:y0 + h, x0:x0 + w][m] = rad[m]
        return out

    def view_radiance(self, k: int, lights) -> np.ndarray:
        """Virtual camera ``k``'s own whole image (H, W, 3), as the real camera's pixels (a mirror image
        after an odd number of reflections): what its region of the one image shows, everywhere."""
        vc = self.image.views[k]
        r = SceneRenderer(self.camera_scene(vc.flipped, None), self.supersample, maps=self.renderer.maps)
        rad = r.radiance(r.geometry(CameraPose(R=vc.pose_R, C=vc.C)), lights)
        return rad[:, ::-1] if vc.flipped else rad


__all__ = ["KaleidoscopeCamera", "is_kaleidoscope"]
