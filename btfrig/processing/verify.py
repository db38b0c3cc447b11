"""``btfrig verify DIR``: is a scan folder intact, and are its products made from what it holds?

Checked, reading only (nothing in the folder is changed):

1. the manifest (typed and consistent, :class:`btfrig.formats.scan.Manifest`);
2. every journal line (typed, of a step of the schedule, files confined to the folder);
3. every file of every record against its sha256;
4. ``btf.zarr``: its content against the digest sealed into it when it was written, and the
   images it records as its sources (``sources``) against the journal's HDR images;
5. ``models/<name>/``: readable, and fitted from the ``btf.zarr`` that is there now (its
   ``source.json`` records the value digest of the cube it was fitted from, and the content
   digest of a sealed one); anything in ``models/`` that is not such a folder (a link, a file, a
   FIFO) is named, not opened.

A scan is "ok" only when every step is captured and intact and nothing above is wrong.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from btfrig.core.io import (
    FileFormatError,
    file_kind,
    parse_json,
    read_inside,
    write_json_atomic,
)
from btfrig.core.limits import MAX_LISTED_PROBLEMS
from btfrig.formats.btfzarr import (
    BTFFormatError,
    attrs_digest,
    check_attrs,
    content_digest,
    open_btf,
    store_attributes,
    values_digest,
)

if TYPE_CHECKING:
    from btfrig.formats.scan import ScanFolder

MODEL_SOURCE = "source.json"
MODEL_SOURCE_FORMAT = "btfrig-model-source"


def record_model_source(model_dir: Path, btf_path: Path, fingerprints: dict | None = None) -> dict:
    """Write ``model_dir/source.json``: which ``btf.zarr`` (path, value digest and, for a sealed
    store, content digest) a model was fitted from, so ``btfrig verify`` can tell when the cube
    changed after the fit, and at which directions its values were measured (the cube's
    ``directions`` attribute: each texel at its own directions after rectification, or the nominal
    table after ``--resample-directions``). ``fingerprints`` (``BTFData``'s, from
    ``open_btf(..., fingerprint=True)``): an unsealed store's value digest from the fit's own read
    of it, not a second one. An unsealed store's content digest is not computed (``null``): it
    would list every directory of the store (one per image and level of a chunk key: 33 000 for
    an 81 x 81 cube of one chunk per image, most of a fit's I/O) for a digest ``verify`` does not
    need, since it matches a model by value when the model records a value digest."""
    try:
        attrs = store_attributes(btf_path)      # (the attributes only: no zarr, no array opened)
    except BTFFormatError:                      # (not strict JSON, e.g. a NaN pixel pitch: zarr reads it)
        attrs = open_btf(btf_path, load=False, allow_sparse=True).attrs
    check_attrs(attrs, btf_path)
    digest = attrs.get("content_sha256")
    vdig = attrs.get("values_sha256")
    if not isinstance(vdig, str):
        vdig = values_digest(btf_path, fingerprints)
    doc = {"format": MODEL_SOURCE_FORMAT, "version": 1, "btf": str(Path(btf_path).resolve()),
           "content_sha256": digest if isinstance(digest, str) else None, "values_sha256": vdig,
           "directions": str(attrs.get("directions", "nominal"))}
    write_json_atomic(Path(model_dir) / MODEL_SOURCE, doc)
    return doc


def _expected_cube(man) -> tuple[tuple, str | None]:
    """The btf.zarr shape (views, lights, H, W, 3) and dtype a rectification of this scan writes
    (H and W from the schedule's output grid; None where the manifest does not say)."""
    nv, nl = len(man.view_dirs), len(man.light_dirs)
    try:
        from btfrig.acquisition.schedule import Schedule
        from btfrig.core.config import validate_config

        out = validate_config(man.schedule, Schedule, "manifest.json (schedule)").output
        pitch = man.sample_size_mm[0] / out.resolution_px
        return (nv, nl, int(round(man.sample_size_mm[1] / pitch)), out.resolution_px, 3), out.dtype
    except Exception:  # noqa: BLE001 - a schedule this btfrig cannot read: compare the tables only
        return (nv, nl, None, None, 3), None


def _check_btf(folder: ScanFolder, journal_sources: list[dict], problems: list[str]) -> dict | None:
    """The scan's btf.zarr: read through the checked open; its shape and dtype compared with the
    manifest's before any digest is computed (a store declaring a shape the scan cannot have is
    refused without reading its values); then its content, values and attributes against the
    digests sealed into it, and its sources against the journal."""
    path = folder.btf_path
    if not os.path.lexists(path):
        return None
    man = folder.manifest()
    if man.scales is not None:
        return _check_scales(folder, path, man, journal_sources, problems)
    return _check_store(folder, path, journal_sources, problems)


def _check_scales(folder: ScanFolder, path: Path, man, journal_sources: list[dict], problems: list[str]) -> dict:
    """A scan with a scale dimension: its btf.zarr of scales (one store per scale, docs/formats.md)
    holds the manifest's scales, and each scale's store is checked as a btf.zarr of its own
    (:func:`_check_store`) against the journal's images of that scale."""
    from btfrig.formats.btfzarr import scale_group, scales_attr, scales_of

    out: dict = {"path": str(path), "sealed": False, "sources_match": False, "content_sha256": None,
                 "values_sha256": None, "scales": []}
    if os.path.islink(path) or not path.is_dir():
        problems.append(f"{path}: not a directory of the scan folder (refused)")
        return out
    sc = man.scales
    try:
        have = scales_of(path)
    except (BTFFormatError, FileFormatError) as exc:
        problems.append(str(exc))
        return out
    if have != scales_attr(sc.joint, sc.units, sc.settings):
        problems.append(f"{path}: not the btf.zarr of this scan's {len(sc.settings)} scales ({sc.joint} at "
                        f"{', '.join(f'{v:g}' for v in sc.settings)} {sc.units}); rectify again")
        return out
    by_step = {s["step"]: s for s in journal_sources}
    for k in range(len(sc.settings)):
        sub = path / scale_group(k)
        wanted = [by_step[i] for i in range(man.n_steps) if man.step_scales[i] == k and i in by_step]
        if not os.path.lexists(sub):
            problems.append(f"{sub}: scale {k} ({sc.joint} {sc.settings[k]:g} {sc.units}) is not rectified")
            out["scales"].append(None)
            continue
        out["scales"].append(_check_store(folder, sub, wanted, problems))
    done = [r for r in out["scales"] if r is not None]
    out["sealed"] = len(done) == len(sc.settings) and all(r["sealed"] for r in done)
    out["sources_match"] = len(done) == len(sc.settings) and all(r["sources_match"] for r in done)
    return out


def _check_store(folder: ScanFolder, path: Path, journal_sources: list[dict], problems: list[str]) -> dict:
    """One btf.zarr (the scan's, or one scale's): see :func:`_check_btf`."""
    out: dict = {"path": str(path), "sealed": False, "sources_match": False, "content_sha256": None,
                 "values_sha256": None}
    if os.path.islink(path) or not path.is_dir():
        problems.append(f"{path}: not a directory of the scan folder (refused)")
        return out
    try:
        data = open_btf(path, load=False, allow_sparse=True)
        want, dtype = _expected_cube(folder.manifest())
        got = tuple(data.shape)
        if any(w is not None and w != g for w, g in zip(want, got)) or (dtype and str(data.btf.dtype) != dtype):
            shown = tuple("?" if w is None else w for w in want)
            problems.append(f"{path}: a cube of shape {got} ({data.btf.dtype}); this scan's is {shown} "
                            f"({dtype or '?'}); its digests were not computed")
            return out
        # (each chunk file read once: the value digest's read hashes the files it reads for the
        # content digest)
        files: dict = {}
        vdig = values_digest(path, file_digests=files) if "values_sha256" in data.attrs else None
        digest = content_digest(path, files)
    except (BTFFormatError, FileFormatError) as exc:
        problems.append(str(exc))
        return out
    except OSError as exc:
        problems.append(f"{path}: unreadable ({exc.strerror or exc})")
        return out
    out["content_sha256"], out["values_sha256"] = digest, vdig
    sealed = data.attrs.get("content_sha256")
    sealed_values = data.attrs.get("values_sha256")
    sealed_attrs = data.attrs.get("attrs_sha256")
    if sealed is None:
        problems.append(f"{path}: no content digest (written by an older btfrig); rectify again to verify it")
    elif sealed_values is not None and sealed_values != vdig:
        problems.append(f"{path}: content changed since it was written (its values differ: value digest mismatch)")
    elif sealed != digest:
        problems.append(f"{path}: content changed since it was written (digest mismatch)")
    elif sealed_attrs is not None and sealed_attrs != attrs_digest(data.attrs):
        problems.append(f"{path}: its attributes (units, pixel pitch, camera model, registration, ...) changed "
                        "since it was written (attribute digest mismatch)")
    else:
        out["sealed"] = True
    sources = data.attrs.get("sources")
    if sources is None:
        problems.append(f"{path}: does not record the images it was made from; rectify again to verify it")
    elif sources != journal_sources:
        got = {(s.get("step"), s.get("sha256")) for s in sources if isinstance(s, dict)}
        want = {(s["step"], s["sha256"]) for s in journal_sources}
        differ = sorted(st for st, _ in (got ^ want) if isinstance(st, int))
        problems.append(f"{path}: made from images that are not the journal's "
                        f"(steps {differ[:10]}{'...' if len(differ) > 10 else ''}); rectify again")
    else:
        out["sources_match"] = True
    return out


def _check_models(folder: ScanFolder, btf: dict | None, problems: list[str]) -> list[dict]:
    """Each model's ``source.json`` against the cube there now: by the value digest when both
    record one (a rechunked cube is the same cube), else by the content digest."""
    from btfrig.models.base import ModelError, read_model_folder

    base = folder.root / "models"
    if os.path.islink(base) or not base.is_dir():
        return []
    out = []
    with os.scandir(base) as it:           # (listed without following a link: is_dir/is_symlink of the entry)
        entries = sorted(it, key=lambda e: e.name)
    for e in entries:
        if e.is_symlink():
            problems.append(f"{e.path}: a symbolic link in models/ (refused: not followed)")
        elif not e.name.startswith(".") and not e.is_dir(follow_symlinks=False):
            # (hidden entries are an interrupted replacement's, which the next fit repairs)
            kind = "a regular file" if e.is_file(follow_symlinks=False) else \
                file_kind(e.stat(follow_symlinks=False).st_mode)
            problems.append(f"{e.path}: {kind} in models/, not a model folder (btfrig fit writes a folder "
                            f"per model)")
    dirs = [Path(e.path) for e in entries if not e.is_symlink() and e.is_dir(follow_symlinks=False)]
    if len(dirs) > MAX_LISTED_PROBLEMS:
        problems.append(f"{base}: {len(dirs)} model folders; the first {MAX_LISTED_PROBLEMS} checked, the rest not")
    for d in dirs[:MAX_LISTED_PROBLEMS]:
        info = {"path": str(d), "readable": False, "source_matches": False}
        out.append(info)
        try:
            read_model_folder(d, quantised=True)      # a quantised model is a model too
            info["readable"] = True
        except (ModelError, OSError) as exc:
            problems.append(f"{d}: {exc}")
            continue
        src = d / MODEL_SOURCE
        try:
            doc = parse_json(read_inside(d, MODEL_SOURCE, 1 << 20, f"the model folder {d}"), src)
        except FileNotFoundError:
            problems.append(f"{d}: no {MODEL_SOURCE} (which btf.zarr it was fitted from is not recorded)")
            continue
        except (FileFormatError, OSError) as exc:
            problems.append(f"{src}: {exc}")
            continue
        doc = doc if isinstance(doc, dict) else {}
        ref = btf
        if btf is not None and btf.get("scales") is not None:
            # a btf.zarr of scales: the model is of the scale's store it records
            ref = next((r for r in btf["scales"] if r and str(Path(r["path"]).resolve()) == doc.get("btf")), None)
        if ref is None or ref.get("content_sha256") is None:
            problems.append(f"{d}: fitted from a btf.zarr that is no longer there")
            continue
        if doc.get("values_sha256") and not ref.get("values_sha256"):
            # a store not sealed with a value digest: computed here, once, for the models that
            # record one (a model fitted from an unsealed store records no content digest)
            try:
                ref["values_sha256"] = values_digest(Path(ref["path"]))
            except (BTFFormatError, FileFormatError, OSError) as exc:
                problems.append(f"{ref['path']}: its value digest cannot be computed ({exc})")
                continue
        key = "values_sha256" if doc.get("values_sha256") and ref.get("values_sha256") else "content_sha256"
        if doc.get(key) != ref[key]:
            problems.append(f"{d}: fitted from another btf.zarr than the one there now; fit again")
        else:
            info["source_matches"] = True
    return out


def verify(folder: ScanFolder, check_files: bool = True) -> dict:
    """Everything :mod:`btfrig.processing.verify` checks, as a JSON-able report with ``ok``."""
    from btfrig.formats.scan import record_sources, verify_scan   # (not imported for a fit's record_model_source)

    ver = verify_scan(folder, check_files=check_files)
    report = ver.as_dict()
    extra: list[str] = []
    st = folder.read_journal()
    man = folder.manifest()
    wanted = [st.records[i] for i in range(man.n_steps) if i in st.records]
    btf = _check_btf(folder, record_sources(wanted), extra)
    report["btf"] = btf
    report["models"] = _check_models(folder, btf, extra)
    report["problems"] += extra
    report["n_problems"] += len(extra)
    report["ok"] = ver.ok and not extra
    return report

