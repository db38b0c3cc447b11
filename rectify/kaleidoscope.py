"""Rectifying one view of a kaleidoscope's one image through its virtual camera.

A kaleidoscope's views are not found by their fiducials (a view shows the sample through the
tube's floor, not the board around it): each is the region of the one image that the facets give
it (:func:`btfrig.rig.kaleidoscope.kaleidoscope_regions`), seen by the real camera reflected in
those facets. :func:`rectify_view` cuts the view out as a proper camera's image
(:meth:`~btfrig.rig.kaleidoscope.KaleidoscopeImage.proper_view`: flipped left-right after an odd
number of reflections), takes the real camera's model for it (:func:`view_camera`: mirrored, the
principal point ``cx' = W - 1 - cx``, the tangential coefficient ``p2' = -p2`` and the thin
prism's ``s1``, ``s2``, when flipped)
and the virtual camera's pose, and resamples the sample's texel grid from it as every image is
(:func:`btfrig.rectify.warp.texel_map`, :func:`~btfrig.rectify.warp.apply_map`); texels whose
footprint leaves the region are not valid.
"""

from __future__ import annotations

import cv2
import numpy as np

from btfrig.calibration.camera import CameraModel, CameraModelError
from btfrig.rectify.warp import apply_map, texel_map


def view_camera(camera: CameraModel, flipped: bool) -> CameraModel:
    """The camera model of a kaleidoscope's view: ``camera``, mirrored left-right when ``flipped``
    (a pinhole or OpenCV model: ``cx' = W - 1 - cx``, ``p2' = -p2``, ``s1' = -s1``, ``s2' = -s2``;
    the radial terms and ``p1`` are symmetric under ``x -> -x``)."""
    if not flipped:
        return camera
    lens = camera.lensmodel
    if lens != "LENSMODEL_PINHOLE" and not lens.startswith("LENSMODEL_OPENCV"):
        raise CameraModelError(f"camera model {lens}: a kaleidoscope's mirrored views need a pinhole or OpenCV "
                               "model (its mirror image)")
    intr = np.array(camera.intrinsics, float)
    W, _ = camera.resolution
    intr[2] = (W - 1) - intr[2]
    # mrcal's OpenCV order: fx fy cx cy k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]]; under x -> -x the
    # radial terms and p1 keep, p2 and the thin prism's x terms s1, s2 change sign
    for i in (7, 12, 13):
        if intr.size > i:
            intr[i] = -intr[i]
    return CameraModel(lens, intr, tuple(camera.resolution), source=f"{camera.source} (mirrored)")


def rectify_view(kimage, view: int, image: np.ndarray, camera: CameraModel, sample_size_mm: tuple[float, float],
                 n_x: int, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rectified texels (n_y, n_x, 3) of view ``view`` of the one ``image`` (H, W, 3) and their
    validity (n_y, n_x), through the view's virtual camera.

    Parameters
    ----------
    kimage : btfrig.rig.kaleidoscope.KaleidoscopeImage
        The regions and virtual cameras of the image (computed for ``camera``'s pinhole core).
    camera : CameraModel
        The real camera's model (the calibration's).
    valid : ndarray, optional
        The image's own validity (the HDR merge's).
    """
    pv = kimage.proper_view(view, image, valid)
    rt = np.r_[cv2.Rodrigues(np.asarray(pv.R, float))[0].ravel(), pv.t]
    tmap = texel_map(view_camera(camera, pv.flipped), rt, sample_size_mm, n_x)
    return apply_map(tmap, pv.image, pv.valid)


def known_views(cfg, camera: CameraModel, records) -> dict:
    """View index -> (camera model dict, rt) of every journaled view of a kaleidoscope on the dome
    rig ``cfg``: the view's virtual camera (the real camera reflected in its facets in order,
    :func:`btfrig.rig.kaleidoscope.virtual_camera`) as the proper camera its extracted image is
    (``camera`` mirrored after an odd number of reflections, :func:`view_camera`), and its pose
    (``x_cam = R x_sample + t``, the sample frame the rig's world); {} for any other rig. The view's
    camera is the record's ``axes["camera"]`` (the dome's camera index)."""
    from btfrig.rig.dome import DomeKinematics, is_dome
    from btfrig.rig.kaleidoscope import Facet, mirror_sequences, real_camera_axes, virtual_camera

    if cfg is None or not is_dome(cfg.chain):
        return {}
    kin = DomeKinematics(cfg)
    if not kin.kaleidoscopes:
        return {}
    out: dict = {}
    cams: dict[int, tuple] = {}
    for rec in records:
        c = int(round(float((rec.axes or {}).get("camera", -1))))
        if not 0 <= c < len(kin.camera_leaf) or kin.camera_leaf[c][0] not in kin.kaleidoscopes:
            continue
        if c not in cams:
            leaf, k = kin.camera_leaf[c]
            d = kin.kaleidoscopes[leaf]
            facets = [Facet.from_mirror(m) for m in d.mirrors]
            vc = virtual_camera(d.camera_mm, real_camera_axes(d.camera_mm), facets, mirror_sequences(d)[k])
            R = vc.pose_R
            rt = np.r_[cv2.Rodrigues(R)[0].ravel(), -R @ vc.C]
            cams[c] = (view_camera(camera, vc.flipped).as_dict(), rt.tolist())
        out[rec.view_index] = cams[c]
    return out


__all__ = ["known_views", "rectify_view", "view_camera"]
