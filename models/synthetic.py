"""Small analytic BTFs for tests, benchmarks and demos (no I/O): a height-field texture shaded
with Lambertian + Blinn-Phong, with cast-shadow-free self-shading and a coloured albedo map.
"""

from __future__ import annotations

import numpy as np

from btfrig.core.directions import dirs_to_vectors

# The Bonn / UBO sampling: 81 directions on 6 elevation rings ([FH09] Fig. 4).
BONN_RINGS = ((0.0, 1), (15.0, 6), (30.0, 12), (45.0, 18), (60.0, 20), (75.0, 24))


def hemisphere_dirs(n: int, max_theta: float = 75.0) -> np.ndarray:
    """(n, 2) (theta, phi) degrees: the 81-direction Bonn rings for n = 81; otherwise one direction
    at the pole and r = ceil(sqrt((n - 1) / 2)) rings up to ``max_theta``, ring j holding a share
    of the directions proportional to j (odd rings rotated by half a step)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    if n == 81 and max_theta == 75.0:
        rings = list(BONN_RINGS)
    else:
        rings = [(0.0, 1)]
        left = n - 1
        r = int(np.ceil(np.sqrt(left / 2))) if left > 0 else 0
        shares = np.arange(1, r + 1, dtype=float)
        counts = np.floor(left * shares / max(shares.sum(), 1)).astype(int)
        if r:
            counts[-1] += left - counts.sum()
        for j, m in enumerate(counts):
            if m > 0:
                rings.append((max_theta * (j + 1) / r, int(m)))
    out = []
    for j, (th, m) in enumerate(rings):
        off = 0.5 * 360.0 / m if j % 2 == 0 and th > 0 else 0.0
        for q in range(m):
            out.append((th, (360.0 * q / m + off) % 360.0))
    return np.array(out, dtype=np.float64)


def height_field(h: int, w: int, seed: int = 0, smooth: float = 2.0) -> np.ndarray:
    """A smooth random periodic height field (H, W), zero-mean, unit-ish amplitude."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((h, w))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    filt = np.exp(-(fx ** 2 + fy ** 2) * (2 * np.pi * smooth) ** 2 / 2)
    z = np.real(np.fft.ifft2(np.fft.fft2(noise) * filt))
    return (z - z.mean()) / (z.std() + 1e-12)


def texture_maps(h: int, w: int, seed: int = 0, bump: float = 0.4):
    """The texture behind :func:`make_btf`: height field (H, W), unit normals (H, W, 3) and a
    coloured albedo (H, W, 3)."""
    rng = np.random.default_rng(seed)
    z = height_field(h, w, seed, smooth=max(1.0, min(h, w) / 8))
    gy, gx = np.gradient(z)
    nrm = np.stack([-bump * gx, -bump * gy, np.ones_like(z)], axis=-1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    base = np.array([0.55, 0.35, 0.2])
    albedo = base * (0.75 + 0.25 * np.tanh(z))[..., None] + 0.05 * rng.random((h, w, 3))
    return z, nrm, albedo


def make_btf(n_views: int = 9, n_lights: int = 9, h: int = 8, w: int = 8, seed: int = 0,
             bump: float = 0.4, specular: float = 0.3, shininess: float = 20.0,
             relief: float = 0.0):
    """Return (btf (n_views, n_lights, h, w, 3) float32, view_dirs, light_dirs).

    ``relief`` > 0 adds the effects that make a real BTF more than a BRDF per texel: the height
    field (``relief`` texels high) casts shadows (horizon test along the light azimuth) and
    shifts the texels seen from oblique views (parallax / masking).
    """
    maps = relief_maps(n_views, n_lights, h, w, seed, bump, relief)
    out = shade_texels(maps, slice(0, h), slice(0, w), specular, shininess)
    return out, maps["view_dirs"], maps["light_dirs"]


def relief_maps(n_views: int, n_lights: int, h: int, w: int, seed: int = 0, bump: float = 0.4,
                relief: float = 0.0) -> dict:
    """Everything :func:`make_btf` shades from, for the whole texture: normals and albedo
    (H, W, 3), the cast-shadow masks (n_lights, H, W) and, per view, the parallax-shifted texel
    each texel shows (n_views, H, W) row and column indices. Small next to the BTF, so a BTF of
    any size can be shaded texel block by texel block (:func:`shade_texels`)."""
    z, nrm, albedo = texture_maps(h, w, seed, bump)
    vd = hemisphere_dirs(n_views)
    ld = hemisphere_dirs(n_lights)
    vv = dirs_to_vectors(vd)
    lv = dirs_to_vectors(ld)
    zt = relief * (z - z.min()) / max(np.ptp(z), 1e-12)
    yy, xx = np.mgrid[0:h, 0:w]
    shadows = np.ones((n_lights, h, w), bool)
    for b, l in enumerate(lv):
        rxy = np.hypot(l[0], l[1])
        if relief > 0 and rxy > 1e-6:
            dx, dy = l[0] / rxy, l[1] / rxy
            rise = l[2] / rxy                      # height gained per texel along the ray
            for t in range(1, max(2, int(np.ceil(4 * relief)) + 1) * 2):
                sy = np.round(yy + t * dy).astype(int) % h
                sx = np.round(xx + t * dx).astype(int) % w
                shadows[b] &= zt[sy, sx] <= zt + t * rise
    rows = np.empty((n_views, h, w), np.int32)
    cols = np.empty((n_views, h, w), np.int32)
    for a, v in enumerate(vv):
        if relief > 0:
            tan_v = np.hypot(v[0], v[1]) / max(v[2], 1e-3)
            off = zt * tan_v
            rows[a] = np.round(yy + off * (v[1] / max(np.hypot(v[0], v[1]), 1e-12))).astype(int) % h
            cols[a] = np.round(xx + off * (v[0] / max(np.hypot(v[0], v[1]), 1e-12))).astype(int) % w
        else:
            rows[a], cols[a] = yy, xx
    return {"view_dirs": vd, "light_dirs": ld, "normals": nrm, "albedo": albedo, "shadows": shadows,
            "rows": rows, "cols": cols}


def shade_texels(maps: dict, r: slice, c: slice, specular: float = 0.3, shininess: float = 20.0) -> np.ndarray:
    """The BTF of texels [r, c] from :func:`relief_maps`: Lambertian + Blinn-Phong at the
    parallax-shifted texel, in cast shadow where its mask says so. (n_v, n_i, b_h, b_w, 3) float32."""
    vv = dirs_to_vectors(maps["view_dirs"])
    lv = dirs_to_vectors(maps["light_dirs"])
    nrm, albedo, shadows = maps["normals"], maps["albedo"], maps["shadows"]
    rows, cols = maps["rows"][:, r, c], maps["cols"][:, r, c]
    out = np.empty((len(vv), len(lv)) + rows.shape[1:] + (3,), dtype=np.float32)
    for a, v in enumerate(vv):
        sy, sx = rows[a], cols[a]
        n_v, alb_v = nrm[sy, sx], albedo[sy, sx]
        ndl = np.clip(np.einsum("hwc,lc->lhw", n_v, lv), 0.0, None) * shadows[:, sy, sx]      # all lights
        hv = (v + lv) / np.linalg.norm(v + lv, axis=1, keepdims=True)
        spec = specular * np.clip(np.einsum("hwc,lc->lhw", n_v, hv), 0.0, None) ** shininess * (ndl > 0)
        out[a] = (alb_v * ndl[..., None] + spec[..., None]).astype(np.float32)
    return out
