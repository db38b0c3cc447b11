"""A camera model: pinhole intrinsics plus OpenCV lens distortion (k1, k2, p1, p2[, k3]).

This is the interface rectification needs; a model comes from a calibration (mrcal) or, on the
simulated rig, from the scene's nominal camera (recorded as such in the manifest).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np

from btfrig.core.errors import InputError


@dataclass(frozen=True)
class CameraModel:
    K: np.ndarray                   # 3x3
    dist: np.ndarray                # (0,) or (4,) / (5,) OpenCV coefficients
    resolution: tuple[int, int]     # width, height
    source: str = "unknown"

    def as_dict(self) -> dict:
        return {"K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).tolist(),
                "resolution": list(self.resolution), "source": self.source}

    @staticmethod
    def from_dict(d: dict) -> "CameraModel":
        K = np.asarray(d["K"], dtype=np.float64)
        dist = np.asarray(d.get("dist", []), dtype=np.float64)
        if K.shape != (3, 3) or dist.shape not in ((0,), (4,), (5,), (8,)):
            raise InputError(f"camera model: K must be 3x3 and dist 0, 4, 5 or 8 long, got {K.shape}, {dist.shape}")
        return CameraModel(K, dist, tuple(int(v) for v in d["resolution"]), d.get("source", "unknown"))

    @staticmethod
    def load(path) -> "CameraModel":
        """Read a camera model JSON file (as written by :meth:`as_dict`); errors name the file."""
        from pathlib import Path

        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read the camera model ({exc})") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: camera model is not valid JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise InputError(f"{path}: camera model must be a JSON object")
        try:
            return CameraModel.from_dict(doc)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: invalid camera model ({exc})") from None

    @property
    def distorted(self) -> bool:
        return self.dist.size > 0 and bool(np.any(self.dist != 0))

    def undistort_pixels(self, px: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates (N, 2) -> ideal pinhole pixel coordinates (N, 2)."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        if not self.distorted:
            return px.reshape(-1, 2)
        return cv2.undistortPoints(px, self.K, self.dist, P=self.K).reshape(-1, 2)

    def distort_pixels(self, px: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixel coordinates (..., 2) -> distorted pixel coordinates (..., 2)."""
        px = np.asarray(px, dtype=np.float64)
        if not self.distorted:
            return px
        shape = px.shape
        flat = px.reshape(-1, 2)
        norm = (flat - self.K[:2, 2]) / np.array([self.K[0, 0], self.K[1, 1]])
        pts3 = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
        out, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(shape)
