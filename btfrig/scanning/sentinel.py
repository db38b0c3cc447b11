"""The drift sentinel of a scan: a reference step (one view, one light) measured again while the
scan runs, so that a light that dims or a sample that slips is found during the night, not in
the rectified cube weeks later. [FH09] section 2 names the constancy of the light and of the
sample's position over a long measurement as a main requirement of a BTF rig.

Each check captures the reference step as a scan step is captured (its planned joint targets,
its LED, its exposure bracket, the HDR merge) into ``DIR/sentinel/NNNN/`` (raw/ and hdr/ named
as in the scan), rectifies it as ``btfrig rectify`` does (the board's fiducials, the pose, the
warp onto the sample's texel grid, here at ``texels`` across) and compares it with the reference
measurement (the first check, or the first after an accepted change):

- the mean of each colour channel over the central 80 % of the sample (the edges are left out,
  so a slip does not bring the holder into the region): ``change = mean / mean_ref - 1``; an LED
  whose output drifts moves all three;
- the sample's position: the shift of the rectified texture against the reference's, by phase
  correlation of the band-passed log luminance (upsampled 50 times:
  :func:`btfrig.rectify.refine.measure_shift`), in texels of the scan (``shift_texels``); the
  fiducial board does not move with a sample that slips on it, so the registration does not
  undo it. A featureless sample gives no shift (noted).

A check is within bounds when every ``|change|`` is at most ``max_change`` and the shift at most
``max_shift_texels``; else, as configured, the scan pauses (the engine's pause: ``btfrig
continue DIR`` goes on and checks again; ``--rebaseline`` accepts the change) or the images
captured since the last good check are marked (their step indices in the check's record) and the
scan goes on. The check after the last step marks in both modes (there is nothing left to pause
for). Every check is a line of ``DIR/sentinel.jsonl`` (appended, fsynced; its frames with their
sha256), read by ``btfrig status`` and plotted in the morning report.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from btfrig.acquisition.control import iso_time
from btfrig.acquisition.engine import PlanStep, SentinelCheck, StepContext, describe
from btfrig.acquisition.executor import expose_step, finish_step, n_frames
from btfrig.core.io import FileFormatError, parse_json, read_exr, read_file_bounded, sha256_file
from btfrig.formats.scan import ScanFolder, ScanFolderError

SENTINEL_LOG = "sentinel.jsonl"
SENTINEL_DIR = "sentinel"
MAX_LOG_BYTES = 64 << 20
INSET = 0.1


class SentinelFolder:
    """Where one check's frames go (``DIR/sentinel/NNNN``), with the scan folder's file names."""

    def __init__(self, root: Path, log_path: Path):
        self.root = Path(root)
        self.log_path = Path(log_path)          # the scan's log (what a capture reports goes there)

    def raw_path(self, view_index: int, light_index: int, exposure_index: int, scale_index: int | None = None) -> Path:
        return self.root / ScanFolder.raw_name(view_index, light_index, exposure_index, scale_index)

    def hdr_path(self, view_index: int, light_index: int, scale_index: int | None = None) -> Path:
        return self.root / ScanFolder.hdr_name(view_index, light_index, scale_index)


@dataclass
class Measurement:
    """One rectified reference image: the channel means over the central region, its grey image."""

    mean: np.ndarray
    grey: np.ndarray
    texels: int


def read_checks(folder: ScanFolder) -> list[dict]:
    """The sentinel's checks of ``folder`` (``sentinel.jsonl``), oldest first; bad lines skipped."""
    path = folder.root / SENTINEL_LOG
    try:
        data = read_file_bounded(path, MAX_LOG_BYTES)
    except FileNotFoundError:
        return []
    out = []
    for line in data.splitlines():
        try:
            doc = parse_json(line, path)
        except FileFormatError:
            continue
        if isinstance(doc, dict) and isinstance(doc.get("check"), int):
            out.append(doc)
    return out


def marked_steps(folder: ScanFolder) -> list[int]:
    """Every step index the sentinel marked (sorted, once)."""
    return sorted({int(s) for c in read_checks(folder) for s in c.get("marked", []) if isinstance(s, int)})


class ScanSentinel:
    """The :class:`~btfrig.acquisition.engine.Sentinel` of a scan folder (module docstring)."""

    def __init__(self, folder: ScanFolder, spec, ref, joints: dict | None, bracket, noise=None):
        from btfrig.calibration.camera import CameraModel
        from btfrig.runtime import scan_manifest

        man = scan_manifest(folder)
        self.folder, self.spec, self.ref, self.joints = folder, spec, ref, joints
        self.bracket, self.noise = bracket, noise
        self.step = PlanStep(("sentinel",), n_frames(bracket), (ref, joints), f"drift sentinel ({describe(ref)})")
        self.every_steps = spec.every_steps
        self.every_s = spec.every_min * 60.0 if spec.every_min else None
        self.action = spec.action
        if man.camera_model is None:
            raise ScanFolderError(f"{folder.manifest_path}: the drift sentinel rectifies its reference, and the "
                                  "manifest has no camera model")
        self.camera = CameraModel.from_dict(man.camera_model.as_json())
        self.board = man.board
        self.sample_mm = tuple(float(v) for v in man.sample_size_mm)
        self.resolution = int(man.schedule.output.resolution_px)
        self.checks = read_checks(folder)
        self._rebaseline = False
        self._base: tuple[int, Measurement] | None = None

    def rebaseline(self) -> None:
        self._rebaseline = True

    # -- measuring ------------------------------------------------------------------------
    def _texels(self, rt) -> int:
        if self.spec.texels:
            return int(self.spec.texels)
        from btfrig.rectify.pose import project_board

        sx, sy = self.sample_mm
        corners = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
        px = project_board(self.camera, rt, corners)
        across = float(min(np.linalg.norm(px[1] - px[0]), np.linalg.norm(px[2] - px[1])))
        return int(max(self.resolution, min(4 * self.resolution, int(across))))

    def rectified(self, hdr: Path, texels: int | None = None) -> Measurement:
        """The reference image ``hdr`` rectified (``texels`` across; None: chosen from the pose)."""
        from btfrig.formats.btfzarr import texel_grid
        from btfrig.rectify.fiducials import detect_board
        from btfrig.rectify.pose import fit_pose
        from btfrig.rectify.warp import rectify_image

        img, valid = read_exr(hdr)
        det = detect_board(img, self.board, self.camera, valid)
        grid, _ = texel_grid(self.sample_mm, 16, 1)
        pose = fit_pose(self.camera, {(0, 0): det}, grid.reshape(-1, 2))
        n = texels or self._texels(pose.fit.rt)
        rect, ok = rectify_image(img, valid, pose.fit.rt, self.camera, self.sample_mm, n)
        h, w = ok.shape
        r0, r1, c0, c1 = int(h * INSET), int(np.ceil(h * (1 - INSET))), int(w * INSET), int(np.ceil(w * (1 - INSET)))
        core = ok[r0:r1, c0:c1]
        if core.mean() < 0.5:
            raise ValueError(f"only {100 * core.mean():.0f} % of the sample's centre is valid in the image")
        mean = rect[r0:r1, c0:c1][core].mean(axis=0).astype(np.float64)
        grey = rect @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        grey = np.where(ok, grey, float(np.mean(grey[ok])))
        return Measurement(mean, grey.astype(np.float32), n)

    def _baseline(self) -> tuple[int, Measurement] | None:
        if self._base is not None:
            return self._base
        bases = [c for c in self.checks if c.get("baseline") == c["check"] and c.get("measured")]
        if not bases:
            return None
        b = bases[-1]
        hdr = [f for f in b["files"] if f["path"].endswith(".exr")][0]
        path = self.folder.path_of(hdr["path"])
        if sha256_file(path) != hdr["sha256"]:
            raise ScanFolderError(f"{path}: the drift sentinel's reference image does not match its checksum")
        self._base = (b["check"], self.rectified(path, int(b["texels"])))
        return self._base

    def measure(self, rig, ctx: StepContext, mark: bool = False) -> SentinelCheck:
        from btfrig.rectify.refine import make_reference, measure_shift

        n = len(self.checks)
        sub = SentinelFolder(self.folder.root / SENTINEL_DIR / f"{n:04d}", self.folder.log_path)
        self.folder.real_dirs((self.folder.root / SENTINEL_DIR, sub.root / "raw", sub.root / "hdr"))
        rec = finish_step(sub, expose_step(rig, sub, self.ref, self.bracket, self.joints), self.noise)
        hdr = sub.hdr_path(self.ref.view_index, self.ref.light_index, self.ref.scale_index)
        files = [{"path": str((sub.root / f["path"]).relative_to(self.folder.root)), "sha256": f["sha256"]}
                 for f in rec["files"]]
        now = time.time()
        doc: dict = {"check": n, "t": round(now, 3), "t_iso": iso_time(now), "step": self.ref.index,
                     "view_index": self.ref.view_index, "light_index": self.ref.light_index,
                     "exposures_s": rec["exposures_s"], "files": files}
        base = None if self._rebaseline else self._baseline()
        try:
            m = self.rectified(hdr, base[1].texels if base is not None else None)
        except Exception as exc:  # noqa: BLE001 - an image that cannot be registered is a failed check
            doc.update(measured=False, ok=False, baseline=base[0] if base else None,
                       reason=f"the reference image could not be rectified: {type(exc).__name__}: {exc}")
            return self._finish(doc, mark)
        doc.update(measured=True, texels=m.texels, mean=[round(float(v), 7) for v in m.mean])
        if base is None:
            self._rebaseline = False
            self._base = (n, m)
            doc.update(baseline=n, ok=True, change=[0.0, 0.0, 0.0], shift_texels=[0.0, 0.0],
                       reason="reference measurement")
            return self._finish(doc, mark)
        k, b = base
        change = m.mean / np.maximum(b.mean, 1e-30) - 1.0
        h, w = b.grey.shape
        crop = (int(w * INSET), int(h * INSET), int(np.ceil(w * (1 - INSET))), int(np.ceil(h * (1 - INSET))))
        sh = measure_shift(make_reference((0, 0), b.grey, crop), m.grey, max_shift_px=w / 4, min_shift_px=0.0)
        scale = self.resolution / m.texels                  # check texels -> scan texels
        shift = [round(sh.dx * scale, 4), round(sh.dy * scale, 4)]
        worst = float(np.max(np.abs(change)))
        dist = float(np.hypot(*shift))
        ok = worst <= self.spec.max_change and dist <= self.spec.max_shift_texels
        why = []
        if worst > self.spec.max_change:
            why.append(f"the reference's mean changed by {100 * worst:.1f} % (bound {100 * self.spec.max_change:g} %)")
        if dist > self.spec.max_shift_texels:
            why.append(f"the sample moved by {dist:.2f} texels (bound {self.spec.max_shift_texels:g})")
        doc.update(baseline=k, ok=ok, change=[round(float(c), 6) for c in change], shift_texels=shift,
                   reason="; ".join(why) if why else "within bounds", **({"shift_note": sh.note} if sh.note else {}))
        return self._finish(doc, mark)

    def _finish(self, doc: dict, mark: bool) -> SentinelCheck:
        if not doc["ok"] and (mark or self.action == "mark"):
            good = [c["t"] for c in self.checks if c.get("ok")]
            since = good[-1] if good else 0.0
            st = self.folder.read_journal()
            doc["marked"] = sorted(int(r.step) for r in st.records.values() if since < r.t_end <= doc["t"])
        self._append(doc)
        self.checks.append(doc)
        values = {"check": doc["check"], "change": doc.get("change"), "shift_texels": doc.get("shift_texels")}
        if "marked" in doc:
            values["marked"] = len(doc["marked"])
        return SentinelCheck(bool(doc["ok"]), f"drift sentinel check {doc['check']}: {doc['reason']}", values)

    def _append(self, doc: dict) -> None:
        line = (json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n").encode()
        fd = os.open(self.folder.root / SENTINEL_LOG, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC,
                     0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)


def scan_sentinel(folder: ScanFolder, spec, steps: list, bracket, joints: dict | None, noise=None) -> ScanSentinel:
    """The sentinel of ``spec`` for a scan of ``steps`` (in capture order): the reference is the
    step ``spec.step`` (default the first in capture order) at its planned joints."""
    from btfrig.core.errors import InputError

    if spec.step is None:
        ref = steps[0]
    else:
        by = {s.index: s for s in steps}
        if spec.step not in by:
            raise InputError(f"{folder.manifest_path}: executor.sentinel.step = {spec.step} is not a step of this scan")
        ref = by[spec.step]
    return ScanSentinel(folder, spec, ref, (joints or {}).get(ref.index), bracket, noise)


def sentinel_plot(checks: list[dict], max_change: float | None = None, max_shift: float | None = None) -> bytes | None:
    """A PNG of the checks over the night: each channel's change of the reference's mean (%) and
    the sample's move (texels) against the time since the first check, the bounds dashed, the
    checks beyond them in red (None without a measured check)."""
    import io

    from matplotlib.figure import Figure

    pts = [c for c in checks if c.get("measured")]
    if not pts:
        return None
    t0 = pts[0]["t"]
    hours = np.array([(c["t"] - t0) / 3600.0 for c in pts])
    change = np.array([c["change"] for c in pts], float) * 100.0
    shift = np.array([np.hypot(*c["shift_texels"]) for c in pts], float)
    bad = np.array([not c["ok"] for c in pts])
    fig = Figure(figsize=(7.0, 4.6), dpi=100)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for k, (name, colour) in enumerate((("red", "#c0392b"), ("green", "#27ae60"), ("blue", "#2c6fbb"))):
        ax1.plot(hours, change[:, k], "o-", color=colour, ms=3, lw=1, label=f"{name} channel")
    if max_change:
        for s in (-1, 1):
            ax1.axhline(s * 100 * max_change, color="0.4", ls="--", lw=0.8)
    ax1.set_ylabel("reference's mean\nchange (%)")
    ax1.legend(fontsize=7, loc="best")
    ax2.plot(hours, shift, "o-", color="0.2", ms=3, lw=1, label="sample's move")
    if max_shift:
        ax2.axhline(max_shift, color="0.4", ls="--", lw=0.8, label="bound")
    ax2.set_ylabel("sample moved\n(scan texels)")
    ax2.set_xlabel("hours since the first check (each point a check of the reference step)")
    for ax, y in ((ax1, change.min(axis=1)), (ax2, shift)):
        if bad.any():
            ax.plot(hours[bad], y[bad], "x", color="#b00020", ms=8, mew=2, label="beyond the bounds")
        ax.grid(alpha=0.3)
    ax2.legend(fontsize=7, loc="best")
    fig.suptitle("drift sentinel: the reference step against its first measurement", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
