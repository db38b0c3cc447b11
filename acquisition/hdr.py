"""Merging an exposure bracket of linear raw frames into scene-linear radiance.

Each frame is demosaiced linearly (rawpy) to v_e = (raw - black) / (white - black) in [0, 1] and
taken with exposure t_e. For a pixel that is unsaturated in exposure e, v_e / t_e estimates the
radiance; with shot-noise-limited frames the variance of that estimate is proportional to
1 / t_e, so the minimum-variance combination weights each estimate by t_e:

    x = sum_e w_e v_e / sum_e w_e t_e,   w_e = 1 if e is unsaturated at the pixel, else 0

(the maximum-likelihood estimate for Poisson counts). A pixel is *valid* when at least one
exposure is unsaturated and the merged signal is above the noise floor of the longest
unsaturated exposure or is genuinely dark (then the longest exposure measured it). Pixels
saturated in every exposure get the lower bound 1 / t_min and are marked invalid.

Units of x: full-scale fractions per second ("relative radiance"); the radiometric scale to
physical units is calibration's job.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Exposure:
    rgb: np.ndarray         # (H, W, 3) float32, normalised linear values
    saturated: np.ndarray   # (H, W) bool, unusable at this exposure
    exposure_s: float


def merge_linear(frames: list[Exposure]) -> tuple[np.ndarray, np.ndarray]:
    """Merge a bracket; returns (radiance (H, W, 3) float32, valid (H, W) bool)."""
    if not frames:
        raise ValueError("HDR merge needs at least one exposure")
    shape = frames[0].rgb.shape
    for f in frames:
        if f.rgb.shape != shape or f.saturated.shape != shape[:2]:
            raise ValueError(f"HDR merge: frame shapes differ ({f.rgb.shape} vs {shape})")
        if not (np.isfinite(f.exposure_s) and f.exposure_s > 0):
            raise ValueError(f"HDR merge: exposure {f.exposure_s!r} is not a positive time")
    # float32 accumulation: at most 16 frames of values in [0, 1], far inside its precision.
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape[:2], np.float32)
    for f in frames:
        ok = ~f.saturated
        num += f.rgb * ok[..., None]
        den += ok * np.float32(f.exposure_s)
    valid = den > 0
    x = num
    np.maximum(x, 0.0, out=x)
    x /= np.where(valid, den, np.float32(1.0))[..., None]
    if not valid.all():
        shortest = min(frames, key=lambda f: f.exposure_s)
        x[~valid] = np.maximum(shortest.rgb[~valid], 1.0) / np.float32(shortest.exposure_s)
    if not np.all(np.isfinite(x)):
        raise FloatingPointError("HDR merge produced non-finite values")
    return x, valid


@dataclass(frozen=True)
class AutoBracket:
    """Per-step automatic bracketing: every pixel gets at least one unsaturated exposure and, where
    the exposure limits allow, its darkest pixels (the ``dark_percentile`` of the merged radiance
    over pixels that are not black) reach ``floor`` of full scale in the longest one.

    The sequence is meter -> shorter by ``ratio`` while anything saturates (down to ``min_s``) ->
    longer by ``ratio`` than the meter while the dark pixels are below the floor (up to
    ``max_s``); at most ``max_frames`` frames in all, returned sorted by time.
    """

    meter_s: float
    ratio: float
    min_s: float
    max_s: float
    max_frames: int
    floor: float
    dark_percentile: float

    def run(self, capture) -> tuple[list[Exposure], list[str]]:
        """``capture(t) -> Exposure``; returns the frames and notes on limits that were hit."""
        frames = [capture(self.meter_s)]
        notes = []
        t = self.meter_s
        while frames[-1].saturated.any() and len(frames) < self.max_frames:
            if t <= self.min_s * (1 + 1e-9):
                notes.append(f"saturated at the shortest exposure {self.min_s:g} s")
                break
            t = max(t / self.ratio, self.min_s)
            frames.append(capture(t))
        if frames[-1].saturated.any() and len(frames) >= self.max_frames:
            notes.append(f"still saturated after {self.max_frames} frames")
        t = self.meter_s
        while len(frames) < self.max_frames:
            x, valid = merge_linear(frames)
            lum = x.mean(axis=-1)
            longest = max(f.exposure_s for f in frames)
            # "black" pixels: below a tenth of the floor even at the longest exposure so far
            lit = lum * longest > 0.1 * self.floor / (self.ratio ** 2)
            if not lit.any():
                break
            dark = float(np.percentile(lum[lit], self.dark_percentile))
            if dark * longest >= self.floor:
                break
            if t >= self.max_s * (1 - 1e-9):
                notes.append(f"dark pixels below the floor at the longest exposure {self.max_s:g} s")
                break
            t = min(t * self.ratio, self.max_s)
            frames.append(capture(t))
        return sorted(frames, key=lambda f: f.exposure_s), notes
