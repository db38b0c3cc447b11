"""Rasterised visibility with pyrender (headless EGL: Mesa llvmpipe on a CPU, the GPU where there
is one). Only depth is read back (float); all shading happens in numpy (sim/render.py), because
pyrender's colour output is 8-bit, gamma-encoded and clamped (PITFALLS).

* :meth:`Rasterizer.camera_depth`: depth along the optical axis for every pixel of a pinhole
  camera (OpenCV convention, pixel centres at integers) -> visible surface points: **masking**.
* :meth:`Rasterizer.ortho_depth`: an orthographic depth map along a direction (a distant light,
  or the ideal orthographic camera of the ground truth).
* :meth:`Rasterizer.shadowed`: points that a distant light does not see: **shadows**, by a depth
  comparison with a slope-scaled bias.

This module is imported only by scenes that ask for ``masking`` or ``shadows``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from btfrig.sim.heightfield import HeightMap, board_mesh
from btfrig.sim.scene import Scene

MAX_SIDE = 4096
_RENDERER = None   # one offscreen renderer per process: deleting one terminates the EGL display


def _release_renderer() -> None:
    """Tear the EGL context down while the interpreter is whole (not in its finalisation), and in
    the order EGL wants: release the context from the thread *before* destroying it, then
    terminate the display and release the thread (pyrender's own ``delete`` destroys the context
    while it is still current). Used by the in-process mode; the worker just exits."""
    global _RENDERER
    r, _RENDERER = _RENDERER, None
    if r is None:
        return
    try:
        from OpenGL import EGL

        p = r._platform
        p.make_current()
        r._renderer.delete()
        EGL.eglMakeCurrent(p._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(p._egl_display, p._egl_context)
        p._egl_context = None
        EGL.eglTerminate(p._egl_display)
        p._egl_display = None
        EGL.eglReleaseThread()
    except Exception:  # noqa: BLE001 - best effort at exit
        pass
    r._renderer = None
    r._platform = None


def _shared_renderer(pr, w: int, h: int):
    global _RENDERER
    if _RENDERER is None:
        import atexit

        _RENDERER = pr.OffscreenRenderer(w, h)
        atexit.register(_release_renderer)
    elif (_RENDERER.viewport_width, _RENDERER.viewport_height) != (w, h):
        _RENDERER.viewport_width, _RENDERER.viewport_height = w, h
    return _RENDERER


class _Worker:
    """The GL worker process (``python -m sim.gl_worker``): pickled requests on its stdin,
    pickled replies on its stdout."""

    def __init__(self):
        import subprocess
        import sys
        import threading
        from pathlib import Path

        env = dict(os.environ)
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, "-m", "btfrig.sim.gl_worker"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, cwd=root)
        self.lock = threading.Lock()

    def call(self, *msg):
        import pickle

        with self.lock:
            if self.proc.poll() is not None:
                raise RuntimeError(f"GL worker (pyrender) exited with code {self.proc.returncode}")
            try:
                pickle.dump(msg, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                self.proc.stdin.flush()
                status, result = pickle.load(self.proc.stdout)
            except (EOFError, BrokenPipeError, pickle.UnpicklingError) as exc:
                raise RuntimeError(f"GL worker (pyrender) died during {msg[0]!r}: {type(exc).__name__}; "
                                   "its messages are on stderr") from None
        if status != "ok":
            raise RuntimeError(f"GL worker: {result}")
        return result

    def close(self) -> None:
        import pickle

        try:
            with self.lock:
                pickle.dump(("quit",), self.proc.stdin)
                self.proc.stdin.close()
            self.proc.wait(timeout=5)
        except Exception:  # noqa: BLE001 - at exit
            self.proc.kill()
            self.proc.wait(timeout=5)
        finally:
            for f in (self.proc.stdout,):
                try:
                    f.close()
                except OSError:
                    pass


_WORKER: _Worker | None = None


def _worker() -> _Worker:
    global _WORKER
    if _WORKER is None or _WORKER.proc.poll() is not None:
        import atexit

        _WORKER = _Worker()
        atexit.register(_close_worker)
    return _WORKER


def _close_worker() -> None:
    global _WORKER
    w, _WORKER = _WORKER, None
    if w is not None:
        w.close()


def import_pyrender():
    """pyrender, headless (EGL) unless the caller chose a platform, with the NumPy 2 fix."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45 uses np.infty (removed in NumPy 2) in Mesh.bounds
    import pyrender

    return pyrender


_OFFSET = None


def sample_offset(pr) -> tuple[float, float]:
    """Where, inside a pixel, the read-back depth was sampled, as (du, dv) in image pixels from
    the pixel centre (columns right, rows down). pyrender renders into a 4x multisampled buffer
    and resolves depth with a nearest blit, which returns one sample (on Mesa llvmpipe the
    first, at (-1/8, +3/8) px); measured once per process on a tilted plane so the cameras can
    be shifted to sample at the pixel centre on any GL implementation."""
    global _OFFSET
    if _OFFSET is not None:
        return _OFFSET
    import trimesh

    B, n, f, dist = 50.0, 64, 64.0, 10.0
    sc = pr.Scene()
    v = np.array([[-B, -B, 0], [B, -B, 0], [B, B, 0], [-B, B, 0]], float)
    sc.add(pr.Mesh.from_trimesh(trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)))
    c = (n - 1) / 2
    U, V = np.meshgrid(np.arange(n), np.arange(n))
    out = []
    t = np.radians(45.0)
    for axis in (0, 1):
        C = dist * np.array([np.sin(t), 0, np.cos(t)])
        z = -C / dist
        x = np.array([np.cos(t), 0, -np.sin(t)]) if axis == 0 else np.array([0.0, 1.0, 0.0])
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        cam = pr.IntrinsicsCamera(f, f, c + 0.5, c + 0.5, znear=1.0, zfar=100.0)
        pose4 = np.eye(4)
        pose4[:3, 0], pose4[:3, 1], pose4[:3, 2], pose4[:3, 3] = x, -y, -z, C
        node = sc.add(cam, pose=pose4)
        sc.main_camera_node = node
        d = np.asarray(_shared_renderer(pr, n, n).render(sc, flags=pr.RenderFlags.DEPTH_ONLY), np.float64)
        sc.remove_node(node)
        ray = np.stack([(U - c) / f, (V - c) / f, np.ones((n, n))], axis=-1) @ R
        zan = -C[2] / ray[..., 2]
        g = np.gradient(zan)[1 - axis]
        inner = (slice(4, -4), slice(4, -4))
        out.append(float(np.median(((d - zan) / g)[inner])))
    _OFFSET = (round(out[0] * 64) / 64, round(out[1] * 64) / 64)
    return _OFFSET


@dataclass
class OrthoView:
    """An orthographic depth map along unit ``d`` (from the scene towards the viewer/light)."""

    depth: np.ndarray      # (H, W) distance from the image plane along -d
    origin: np.ndarray     # image-plane centre (world mm)
    x_axis: np.ndarray
    y_axis: np.ndarray     # image rows run along +y_axis
    z_axis: np.ndarray     # = -d
    px_mm: tuple[float, float]
    half: tuple[float, float]
    offset: tuple[float, float] = (0.0, 0.0)   # where in a pixel the depth was sampled

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(col, row, depth) of world points (..., 3)."""
        q = pts - self.origin
        a = q @ self.x_axis
        b = q @ self.y_axis
        z = q @ self.z_axis
        col = (a + self.half[0]) / self.px_mm[0] - 0.5 - self.offset[0]
        row = (b + self.half[1]) / self.px_mm[1] - 0.5 - self.offset[1]
        return col, row, z

    def sample(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Bilinear depth at (col, row) of any shape."""
        import cv2

        shape = np.shape(col)
        n = int(np.prod(shape))
        w = min(max(n, 1), 4096)
        pad = (-n) % w
        c = np.pad(np.ravel(col).astype(np.float32), (0, pad)).reshape(-1, w)
        r = np.pad(np.ravel(row).astype(np.float32), (0, pad)).reshape(-1, w)
        out = cv2.remap(self.depth, c, r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.ravel()[:n].reshape(shape)


def _frame(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = -d / np.linalg.norm(d)
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return x, y, z


class GLScene:
    """The board and the sample's relief as one pyrender mesh (lives in the GL worker process,
    or in-process with ``BTFRIG_GL_INPROCESS=1``), rendered by the process's one renderer."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, half_board: float):
        pyrender = import_pyrender()
        import trimesh

        self._pr = pyrender
        mesh = pyrender.Mesh.from_trimesh(trimesh.Trimesh(verts, faces, process=False), smooth=False)
        self.gl_scene = pyrender.Scene()
        self.gl_scene.add(mesh)
        self.half_board = half_board
        self.half_plane = float(np.abs(verts[:, :2]).max())
        self.z_max = float(verts[:, 2].max())
        self.renders = 0

    def _render(self, camera, pose4: np.ndarray, w: int, h: int) -> np.ndarray:
        pr = self._pr
        renderer = _shared_renderer(pr, w, h)
        node = self.gl_scene.add(camera, pose=pose4)
        self.gl_scene.main_camera_node = node
        try:
            depth = renderer.render(self.gl_scene, flags=pr.RenderFlags.DEPTH_ONLY)
        finally:
            self.gl_scene.remove_node(node)
        self.renders += 1
        return np.asarray(depth, np.float32)

    def camera_depth(self, K: np.ndarray, R: np.ndarray, C: np.ndarray, w: int, h: int) -> np.ndarray:
        """Depth along the optical axis (mm; 0 where nothing is hit) of a ``w`` x ``h`` pinhole
        image with intrinsics ``K`` (OpenCV: pixel centres at integers) at world pose (R, C)."""
        pr = self._pr
        dist = float(np.linalg.norm(C))
        reach = 2.0 * self.half_plane + self.z_max
        # the board plane runs under the camera: its nearest point is C_z above it
        znear = max(min(dist - 2.0 * self.half_board - self.z_max, 0.9 * (float(C[2]) - self.z_max)), 0.5)
        du, dv = sample_offset(pr)
        cam = pr.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5 + du, K[1, 2] + 0.5 + dv, znear=znear,
                                  zfar=dist + reach)
        pose4 = np.eye(4)
        pose4[:3, 0], pose4[:3, 1], pose4[:3, 2] = R[0], -R[1], -R[2]
        pose4[:3, 3] = C
        return self._render(cam, pose4, w, h)

    def ortho_depth(self, d: np.ndarray, px_mm: float, extent_mm: float | None = None) -> OrthoView:
        """Orthographic depth along unit ``d`` covering the board (or the central square of half
        size ``extent_mm``) with pixels of about ``px_mm``."""
        pr = self._pr
        d = np.asarray(d, float) / np.linalg.norm(d)
        x, y, z = _frame(d)
        B = self.half_board if extent_mm is None else extent_mm
        corners = np.array([[sx * B, sy * B, zz] for sx in (-1, 1) for sy in (-1, 1) for zz in (0.0, self.z_max)])
        a, b = corners @ x, corners @ y
        mid = x * (a.max() + a.min()) / 2 + y * (b.max() + b.min()) / 2
        ha = max((a.max() - a.min()) / 2, 1e-3)
        hb = max((b.max() - b.min()) / 2, 1e-3)
        W = int(min(max(np.ceil(2 * ha / px_mm), 8), MAX_SIDE))
        H = int(min(max(np.ceil(2 * hb / px_mm), 8), MAX_SIDE))
        dist = 4.0 * (self.half_board + self.z_max) + 10.0
        origin = mid + d * dist
        n, f = dist - 2 * (self.half_board + self.z_max) - 1.0, dist + 2 * (self.half_board + self.z_max) + 1.0
        cam = pr.OrthographicCamera(xmag=ha, ymag=hb, znear=n, zfar=f)
        pose4 = np.eye(4)
        pose4[:3, 0], pose4[:3, 1], pose4[:3, 2] = x, -y, -z
        pose4[:3, 3] = origin
        dp = self._render(cam, pose4, W, H).astype(np.float64)
        # pyrender linearises every depth buffer as a perspective one: undo that, then apply the
        # orthographic mapping (window depth linear in eye depth).
        ok = dp > 0
        depth = np.full(dp.shape, f, np.float64)
        depth[ok] = f + n - n * f / dp[ok]
        return OrthoView(depth.astype(np.float32), origin, x, y, z, (2 * ha / W, 2 * hb / H), (ha, hb),
                         sample_offset(pr))


class Rasterizer:
    """Visibility of one scene's board and relief: camera depth, orthographic depth, shadows.

    The pyrender work runs in a separate worker process (:mod:`sim.gl_worker`), so the GL driver
    (its threads, its EGL teardown at exit, a driver crash) stays out of the caller's process and
    pyrender is never imported there; arrays come back by pickle over a pipe (no measurable cost
    next to the render at 1024 px). ``BTFRIG_GL_INPROCESS=1`` renders in-process.
    """

    def __init__(self, scene: Scene, hm: HeightMap | None):
        verts, faces = board_mesh(scene, hm)
        self.half_board = scene.board.size_mm / 2 * 1.1          # what shadow maps cover
        self.z_max = float(verts[:, 2].max())
        self.relief_pitch = hm.pitch_mm if hm is not None else 0.2
        self._light_cache: dict = {}
        self.renders = 0
        if os.environ.get("BTFRIG_GL_INPROCESS") == "1":
            self._local = GLScene(verts, faces, self.half_board)
            self._key = None
        else:
            self._local = None
            self._key = _worker().call("mesh", verts, faces, self.half_board)

    def _call(self, op: str, *args):
        self.renders += 1
        if self._local is not None:
            return getattr(self._local, op)(*args)
        return _worker().call(op, self._key, *args)

    def camera_depth(self, K: np.ndarray, R: np.ndarray, C: np.ndarray, w: int, h: int) -> np.ndarray:
        """See :meth:`GLScene.camera_depth`."""
        return self._call("camera_depth", np.asarray(K, float), np.asarray(R, float), np.asarray(C, float),
                          int(w), int(h))

    def ortho_depth(self, d: np.ndarray, px_mm: float, extent_mm: float | None = None) -> OrthoView:
        """See :meth:`GLScene.ortho_depth`."""
        return self._call("ortho_depth", np.asarray(d, float), float(px_mm), extent_mm)

    def clear_cache(self) -> None:
        """Forget the light depth maps (they are rendered again when needed)."""
        self._light_cache.clear()

    def close(self) -> None:
        """Drop this scene's light maps and its mesh in the worker (the rasteriser is unusable
        afterwards)."""
        self._light_cache.clear()
        if self._key is not None and _WORKER is not None:
            try:
                _WORKER.call("drop", self._key)
            except RuntimeError:
                pass
            self._key = None

    def light_view(self, l: np.ndarray) -> OrthoView:
        key = tuple(np.round(l, 9))
        v = self._light_cache.get(key)
        if v is None:
            if len(self._light_cache) > 256:
                self._light_cache.clear()
            v = self.ortho_depth(l, self.relief_pitch / 1.5)
            self._light_cache[key] = v
        return v

    def shadowed(self, l: np.ndarray, pts: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
        """True where a distant light from unit ``l`` is blocked before reaching ``pts``."""
        lv = self.light_view(l)
        col, row, z = lv.project(pts)
        occ = lv.sample(col, row)
        px = max(lv.px_mm)
        if normals is None:
            cos_nl = np.full(z.shape, abs(float(l[2])))
        else:
            cos_nl = np.abs(normals @ np.asarray(l, float))
        tan_nl = np.sqrt(np.clip(1 - cos_nl ** 2, 0, 1)) / np.maximum(cos_nl, 0.035)
        bias = px * (1.0 + 1.5 * tan_nl) + 2e-3
        h, w = lv.depth.shape
        inside = (col >= 0) & (row >= 0) & (col <= w - 1) & (row <= h - 1)   # off the map: lit
        return inside & (z > occ + bias)
