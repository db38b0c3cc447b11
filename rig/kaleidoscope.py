"""A kaleidoscope's one image: which pixels of the real camera show which virtual view.

A kaleidoscope (Han & Perlin 2003, [FH09] Sec. 2, ref. [39]) is a tube of planar mirror facets
over the sample; the real camera looks down it and takes ONE image in which each facet (and each
reflection of a facet in another) shows the sample from one virtual viewpoint: the camera
reflected in the facets the ray met, in order. This module traces every pixel's ray through the
facets (bounded convex polygons, their outlines in the chain: :class:`~rig.chain.Mirror`) and
labels it with the sequence of facets it was reflected by before it reached the sample plane, so
that the region of every virtual view in the image and that view's camera are known:

* a ray that leaves the real camera ``C`` along ``d`` and meets facet ``k`` (plane point ``p``,
  unit normal ``n`` facing the inside of the tube) at ``x`` goes on from ``x`` along
  ``d - 2 (d . n) n`` (a ray that meets a facet's back, or the sample plane outside the tube, or
  more facets than ``max_bounces``, shows no view: label -1);
* unfolded, the reflected ray is the straight ray of the virtual camera ``H C + 2 (p . n) n``
  (``H = I - 2 n n^T``) with axes ``H R``: for a sequence ``k_1 .. k_m`` the products in that order
  (:func:`virtual_camera`), the same viewpoints :func:`rig.chain.mirror_viewpoints` lists. The
  virtual camera has the real camera's intrinsics; with an odd number of reflections its axes are
  left-handed (a mirror image), so as a proper camera it is the one with its x axis reversed and
  its image flipped left-right (:attr:`VirtualCamera.flipped`).

Conditioning: a ray that grazes a facet (``|d . n|`` below 1e-9) or meets it within 1e-9 mm of its
last hit is not taken as a hit; the labels are at pixel centres, so a region's edge is exact to
half a pixel (the facets' edges are not antialiased). A lens's distortion enters through each
pixel's ray (``rays``: the camera model's unprojection), so the regions are the lens's too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Label of a pixel that shows no virtual view (the tube's housing, past the facets, too many bounces).
NO_VIEW = -1


@dataclass(frozen=True)
class Facet:
    """A bounded planar mirror: ``outline`` (N, 3) a convex polygon on the plane through ``point``
    with unit ``normal`` (the reflecting side)."""

    point: np.ndarray
    normal: np.ndarray
    outline: np.ndarray

    @classmethod
    def from_mirror(cls, m) -> "Facet":
        if m.outline_mm is None:
            raise ValueError("a kaleidoscope's mirror needs its facet's outline (outline_mm): an unbounded plane "
                             "has no region in the image")
        n = np.asarray(m.normal, float)
        return cls(np.asarray(m.point_mm, float), n / np.linalg.norm(n), np.asarray(m.outline_mm, float))

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Whether points ``x`` (M, 3) on the plane are inside the outline (edges included)."""
        v = self.outline
        e = np.roll(v, -1, axis=0) - v                                   # (N, 3) edges
        orient = np.sign(np.cross(v[1] - v[0], v[2] - v[0]) @ self.normal)
        side = orient * (np.cross(e[None], x[:, None, :] - v[None]) @ self.normal)     # (M, N)
        return (side >= -1e-9).all(axis=1)


@dataclass(frozen=True)
class VirtualCamera:
    """The real camera seen through a sequence of facets: centre ``C`` (mm), axes ``A`` (3 x 3,
    columns = the camera's x, y, z in the world; left-handed after an odd number of reflections),
    and the same intrinsics. ``pose_R`` (rows = axes, proper) with ``flipped``: the proper camera
    whose image, flipped left-right, is this one's."""

    sequence: tuple[int, ...]
    C: np.ndarray
    A: np.ndarray

    @property
    def flipped(self) -> bool:
        return bool(np.linalg.det(self.A) < 0)

    @property
    def pose_R(self) -> np.ndarray:
        A = self.A @ np.diag([-1.0, 1.0, 1.0]) if self.flipped else self.A
        return A.T

    def project(self, K: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Pixels (M, 2) of world points (M, 3) in this (mirror-image) camera: the real camera's pixels."""
        pc = (np.asarray(pts, float) - self.C) @ self.A
        uv = pc @ np.asarray(K, float).T
        return uv[:, :2] / uv[:, 2:3]


def is_kaleidoscope(directions) -> bool:
    """Whether a chain's ``Directions`` are a kaleidoscope's: mirrors with bounded facets (one real
    camera whose one image holds every view)."""
    return (getattr(directions, "sampling", None) == "mirrors" and bool(directions.mirrors)
            and all(m.outline_mm is not None for m in directions.mirrors))


def mirror_sequences(directions) -> list[tuple[int, ...]]:
    """The facet sequence of every viewpoint of a ``sampling = "mirrors"`` leaf, in its order."""
    from btfrig.rig.chain import mirror_viewpoints

    d = directions
    return [s for _, s in mirror_viewpoints(d.camera_mm, d.mirrors, d.max_bounces, d.max_theta_deg)]


def leaf_regions(directions, K: np.ndarray, size: tuple[int, int], rays: np.ndarray | None = None
                 ) -> "KaleidoscopeImage":
    """:func:`kaleidoscope_regions` of a kaleidoscope leaf's ``Directions`` for a camera of pinhole
    core ``K`` and ``size`` (width, height), its pixels' ``rays`` through the lens where given."""
    d = directions
    return kaleidoscope_regions(d.camera_mm, d.mirrors, d.max_bounces, mirror_sequences(d), K, size, rays)


def real_camera_axes(camera_mm) -> np.ndarray:
    """Axes (columns x, y, z) of the real camera at ``camera_mm`` aimed at the origin, image x
    horizontal (as :func:`rig.chain.camera_array_pose`)."""
    from btfrig.core.directions import Direction
    from btfrig.rig.chain import camera_array_pose

    c = np.asarray(camera_mm, float)
    R, _ = camera_array_pose(Direction.from_unit(c / np.linalg.norm(c)), float(np.linalg.norm(c)))
    return R


def virtual_camera(camera_mm, axes: np.ndarray, facets: list[Facet], sequence: tuple[int, ...]) -> VirtualCamera:
    """The camera at ``camera_mm`` with ``axes`` reflected in the facets of ``sequence``, in the
    order a ray from the camera meets them."""
    C = np.asarray(camera_mm, float).copy()
    A = np.asarray(axes, float).copy()
    for k in sequence:
        f = facets[k]
        H = np.eye(3) - 2.0 * np.outer(f.normal, f.normal)
        C = C - 2.0 * float((C - f.point) @ f.normal) * f.normal
        A = H @ A
    return VirtualCamera(tuple(sequence), C, A)


def trace(origin, dirs: np.ndarray, facets: list[Facet], max_bounces: int
          ) -> tuple[list[tuple[int, ...] | None], np.ndarray]:
    """Follow rays from ``origin`` along ``dirs`` (M, 3) through ``facets`` to the sample plane
    z = 0 (see the module docstring).

    Returns
    -------
    sequences : list
        Per ray the facets it was reflected by, in order, or None (no view).
    landing : ndarray (M, 3)
        Where each ray meets the sample plane (NaN for None).
    """
    d = np.asarray(dirs, float).copy()
    M = len(d)
    o = np.broadcast_to(np.asarray(origin, float), (M, 3)).copy()
    codes = np.zeros(M, np.int64)               # the sequence, base len(facets) + 1
    alive = np.ones(M, bool)
    done = np.zeros(M, bool)
    landing = np.full((M, 3), np.nan)
    base = len(facets) + 1
    for bounce in range(max_bounces + 2):
        idx = np.flatnonzero(alive & ~done)
        if idx.size == 0:
            break
        oo, dd = o[idx], d[idx]
        best_t = np.full(idx.size, np.inf)
        best_k = np.full(idx.size, -1)
        back = np.zeros(idx.size, bool)
        for k, f in enumerate(facets):
            den = dd @ f.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((f.point - oo) @ f.normal) / den
            ok = (np.abs(den) > 1e-9) & (t > 1e-9) & (t < best_t)
            if ok.any():
                x = oo[ok] + t[ok, None] * dd[ok]
                inside = np.zeros(idx.size, bool)
                inside[ok] = f.contains(x)
                front = inside & (den < 0)
                hit_back = inside & (den > 0)
                best_t = np.where(front | hit_back, t, best_t)
                best_k = np.where(front, k, np.where(hit_back, -1, best_k))
                back = np.where(front, False, np.where(hit_back, True, back))
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = np.where(dd[:, 2] < -1e-12, -oo[:, 2] / dd[:, 2], np.inf)
        floor = (t0 < best_t) & np.isfinite(t0)
        # the sample plane: a view when the ray is inside the tube there (on the inner side of every facet)
        if floor.any():
            x0 = oo[floor] + t0[floor, None] * dd[floor]
            inside_floor = np.ones(len(x0), bool)
            for f in facets:
                inside_floor &= (x0 - f.point) @ f.normal >= -1e-9
            land = idx[floor]
            landing[land[inside_floor]] = x0[inside_floor]
            done[land[inside_floor]] = True
            alive[land[~inside_floor]] = False
        refl = ~floor & (best_k >= 0) & ~back
        alive[idx[~floor & ~refl]] = False                      # a facet's back, or nothing ahead
        if bounce >= max_bounces:
            alive[idx[refl]] = False                            # one reflection more than the views have
            continue
        r = idx[refl]
        if r.size:
            kk = best_k[refl]
            n = np.stack([facets[k].normal for k in kk])
            x = o[r] + best_t[refl, None] * d[r]
            d[r] = d[r] - 2.0 * np.einsum("ij,ij->i", d[r], n)[:, None] * n
            o[r] = x
            codes[r] = codes[r] * base + (kk + 1)
    seqs: list[tuple[int, ...] | None] = []
    for m in range(M):
        if not done[m]:
            seqs.append(None)
            continue
        c, s = int(codes[m]), []
        while c:
            s.append(c % base - 1)
            c //= base
        seqs.append(tuple(reversed(s)))
    landing[~done] = np.nan
    return seqs, landing


@dataclass(frozen=True)
class ProperView:
    """One view of a kaleidoscope's image as a proper camera sees it (:meth:`KaleidoscopeImage.proper_view`)."""

    image: np.ndarray       # (H, W[, C]) float32, 0 outside the region
    valid: np.ndarray       # (H, W) bool: the region (and the image's own validity)
    K: np.ndarray           # the real camera's pinhole core, principal point mirrored when flipped
    R: np.ndarray           # world -> camera rotation (rows = the camera's axes)
    t: np.ndarray           # x_cam = R x_world + t
    flipped: bool           # mirrored left-right (an odd number of reflections)


@dataclass
class KaleidoscopeImage:
    """The regions of a kaleidoscope's one image (:func:`kaleidoscope_regions`)."""

    labels: np.ndarray                  # (H, W) int: the view index of each pixel, NO_VIEW where none
    landing: np.ndarray                 # (H, W, 3) the sample-plane point each pixel sees (NaN: none)
    views: list[VirtualCamera]          # per view index (the chain's viewpoint order)
    K: np.ndarray

    def mask(self, view: int) -> np.ndarray:
        return self.labels == view

    def pixels(self) -> np.ndarray:
        """Pixel count of every view's region."""
        return np.bincount(self.labels[self.labels >= 0], minlength=len(self.views))

    def bounding_box(self, view: int) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) of the region's pixels (inclusive), None when empty."""
        ys, xs = np.nonzero(self.mask(view))
        if ys.size == 0:
            return None
        return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())

    def proper_view(self, view: int, image: np.ndarray, valid: np.ndarray | None = None) -> "ProperView":
        """View ``view`` cut out of the one ``image`` as a proper camera's image: its region's pixels
        (``valid``: the region, and ``valid`` where given), flipped left-right after an odd number
        of reflections, with that camera's pinhole core and pose (``x_cam = R x + t``)."""
        vc = self.views[view]
        m = self.mask(view) if valid is None else self.mask(view) & np.asarray(valid, bool)
        img = np.where(m[..., None] if image.ndim == 3 else m, image, 0).astype(np.float32)
        K = self.K.copy()
        if vc.flipped:
            img, m = img[:, ::-1], m[:, ::-1]
            K[0, 2] = (self.labels.shape[1] - 1) - K[0, 2]
        R = vc.pose_R
        return ProperView(np.ascontiguousarray(img), np.ascontiguousarray(m), K, R, -R @ vc.C, vc.flipped)

    def extract(self, image: np.ndarray, view: int, fill: float = np.nan) -> np.ndarray:
        """The view ``view`` cut out of the kaleidoscope's ``image`` (H, W[, C]): its region's pixels
        as they are (the virtual camera's own pixels: this view's camera is :attr:`views`\\[view],
        a mirror image after an odd number of reflections), ``fill`` elsewhere."""
        m = self.mask(view)
        out = np.full(image.shape, fill, dtype=np.result_type(image.dtype, np.float32))
        out[m] = image[m]
        return out


def kaleidoscope_regions(camera_mm, mirrors, max_bounces: int, viewpoints: list[tuple[int, ...]],
                         K: np.ndarray, size: tuple[int, int], rays: np.ndarray | None = None) -> KaleidoscopeImage:
    """Which pixel of the real camera (at ``camera_mm``, aimed at the origin, intrinsics ``K``,
    ``size`` = (width, height)) shows which virtual view, the views being the mirror sequences
    ``viewpoints`` (in the chain's order: :func:`rig.chain.mirror_viewpoints`); a pixel whose
    sequence is not among them (a viewpoint above the chain's ``max_theta_deg``, or the same
    direction by a longer sequence) shows none. ``rays`` (H, W, 3): each pixel centre's ray in the
    camera frame through the lens (its distortion undone); default the pinhole ``K``'s."""
    facets = [Facet.from_mirror(m) for m in mirrors]
    W, H = size
    axes = real_camera_axes(camera_mm)
    if rays is None:
        u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        cam_rays = np.stack([u.ravel(), v.ravel(), np.ones(W * H)], axis=1) @ np.linalg.inv(np.asarray(K, float)).T
    else:
        cam_rays = np.asarray(rays, float).reshape(-1, 3)
        if cam_rays.shape[0] != W * H or not np.isfinite(cam_rays).all():
            raise ValueError(f"rays: {np.shape(rays)} is not one finite ray per pixel of {W} x {H}")
    dirs = cam_rays @ axes.T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    seqs, landing = trace(camera_mm, dirs, facets, max_bounces)
    index = {tuple(s): i for i, s in enumerate(viewpoints)}
    labels = np.array([NO_VIEW if s is None else index.get(s, NO_VIEW) for s in seqs], np.int64)
    landing[labels < 0] = np.nan
    views = [virtual_camera(camera_mm, axes, facets, tuple(s)) for s in viewpoints]
    return KaleidoscopeImage(labels.reshape(H, W), landing.reshape(H, W, 3), views, np.asarray(K, float))


def tube_outlines(mirrors, height_mm: float) -> list[list[tuple[float, float, float]]]:
    """The facets of a tube of planar ``mirrors`` (each plane meeting its two neighbours in the
    list's cyclic order) from the sample plane z = 0 up to ``height_mm``: per mirror the quad
    [bottom with the previous, bottom with the next, top with the next, top with the previous]."""
    planes = [(np.asarray(m.point_mm, float), np.asarray(m.normal, float) / np.linalg.norm(m.normal))
              for m in mirrors]

    def corner(i: int, j: int, z: float) -> tuple[float, float, float]:
        (p1, n1), (p2, n2) = planes[i], planes[j]
        A = np.array([n1, n2, [0.0, 0.0, 1.0]])
        b = np.array([p1 @ n1, p2 @ n2, z])
        if abs(np.linalg.det(A)) < 1e-9:
            raise ValueError(f"mirrors {i} and {j} are parallel: no tube edge")
        return tuple(float(round(x, 4)) for x in np.linalg.solve(A, b))

    n = len(planes)
    out = []
    for i in range(n):
        prev, nxt = (i - 1) % n, (i + 1) % n
        out.append([corner(i, prev, 0.0), corner(i, nxt, 0.0), corner(i, nxt, height_mm), corner(i, prev, height_mm)])
    return out


__all__ = ["NO_VIEW", "Facet", "KaleidoscopeImage", "ProperView", "VirtualCamera", "is_kaleidoscope", "kaleidoscope_regions",
           "leaf_regions", "mirror_sequences", "real_camera_axes",
           "trace", "tube_outlines", "virtual_camera"]
