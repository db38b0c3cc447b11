"""A scan folder is untrusted input: typed manifest and journal, records confined to the folder
and to the schedule, bad lines reported with their line number and field, readers that never
write, and files that are not regular files refused rather than followed or blocked on."""

import hashlib
import json
import os
from pathlib import Path

import pytest

from btfrig import scanning
from btfrig.cli import main
from btfrig.formats.scan import JournalRecord, ScanFolder, ScanFolderError, verify_scan
from conftest import oracle_scan


def forge(folder: ScanFolder, step: int, content: bytes = b"") -> dict:
    """A journal record of ``step`` whose files are written with arbitrary bytes (right checksums)."""
    man = folder.manifest()
    v, l = man.pairs[step]
    files = []
    for rel in folder.expected_files(v, l, 2):
        data = content or f"{rel} of step {step}".encode()
        p = folder.root / rel
        p.write_bytes(data)
        files.append({"path": rel, "sha256": hashlib.sha256(data).hexdigest()})
    return {"step": step, "view_index": v, "light_index": l, "view": list(man.view_dirs[v]),
            "light": list(man.light_dirs[l]), "axes": {"camera": 1.0}, "exposures_s": [0.01, 0.04],
            "valid_fraction": 1.0, "files": files, "t_start": 1000.0 + step, "t_end": 1001.0 + step}


@pytest.fixture
def folder(tmp_path, small_scene, small_schedule) -> ScanFolder:
    f = oracle_scan(tmp_path / "scan", small_schedule, small_scene)
    for step in range(4):
        f.append_record(forge(f, step))
    return f


def snapshot(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        st = os.lstat(p)
        out[str(p.relative_to(root))] = (st.st_mode, st.st_size, st.st_mtime_ns,
                                         p.read_bytes() if p.is_file() and not p.is_symlink() else None)
    return out


def append_line(folder: ScanFolder, line: str | bytes) -> None:
    with open(folder.journal_path, "ab") as f:
        f.write(line if isinstance(line, bytes) else (line + "\n").encode())


def test_valid_records_are_typed_and_read_back(folder):
    st = folder.read_journal()
    assert sorted(st.records) == [0, 1, 2, 3] and not st.problems
    rec = st.records[2]
    assert isinstance(rec, JournalRecord) and rec.files[0].path == "raw/v000_l002_e0.dng"
    assert rec.view_actual is None and not hasattr(rec, "__getitem__")        # a typed record, not a dict
    assert rec.as_json()["files"][1]["sha256"] == rec.files[1].sha256 and "view_actual" not in rec.as_json()
    assert verify_scan(folder).steps_intact == 4


@pytest.mark.parametrize("path", ["../outside.exr", "/etc/passwd", "hdr/../../outside.exr", "hdr//x.exr"])
def test_record_naming_a_path_outside_the_folder_is_refused(folder, tmp_path, path, capsys):
    outside = tmp_path / "outside.exr"
    outside.write_bytes(b"secret")
    rec = forge(folder, 5)
    rec["files"][-1] = {"path": path, "sha256": hashlib.sha256(b"secret").hexdigest()}
    append_line(folder, json.dumps(rec))
    st = folder.read_journal()
    assert 5 not in st.records
    (p,) = st.problems
    assert p.line == 5 and "refused" in p.message
    assert main(["status", str(folder.root), "--verify", "--json"]) == 3
    out = json.loads(capsys.readouterr().out)
    assert out["steps_done"] == 4 and not out["complete"] and "journal.jsonl:5" in out["problems"][0]


def test_step_outside_the_schedule_is_refused(folder, capsys):
    rec = forge(folder, 0)
    rec["step"] = 9999
    append_line(folder, json.dumps(rec))
    rec = forge(folder, 1)
    rec["step"] = 6                      # step 6 is not (view 0, light 1)
    append_line(folder, json.dumps(rec))
    st = folder.read_journal()
    assert sorted(st.records) == [0, 1, 2, 3]
    msgs = [str(p) for p in st.problems]
    assert "journal.jsonl:5" in msgs[0] and "outside the schedule's 9 steps" in msgs[0]
    assert "journal.jsonl:6" in msgs[1] and "not (view 0, light 1)" in msgs[1]
    assert main(["status", str(folder.root), "--json"]) == 3
    out = json.loads(capsys.readouterr().out)
    assert out["steps_done"] == 4 and out["fraction"] == pytest.approx(4 / 9) and out["eta_s"] > 0


@pytest.mark.parametrize("mutate, field", [
    (lambda r: r.pop("t_end"), "t_end"),
    (lambda r: r["files"][0].pop("path"), "files[0].path"),
    (lambda r: r.update(step="3"), "step"),
    (lambda r: r.update(valid_fraction=True), "valid_fraction"),
    (lambda r: r.update(exposures_s=[0.01, -1.0]), "exposures_s"),
    (lambda r: r.update(t_end=1.0), "(top level)"),
    (lambda r: r.update(extra_key=1), "extra_key"),
    (lambda r: r["files"][0].update(sha256="XYZ"), "files[0].sha256"),
])
def test_malformed_record_is_reported_with_line_and_field(folder, mutate, field):
    rec = forge(folder, 4)
    mutate(rec)
    append_line(folder, json.dumps(rec))
    st = folder.read_journal()
    assert 4 not in st.records
    assert st.problems and st.problems[0].line == 5
    assert any((p.field or "(top level)") == field for p in st.problems), [str(p) for p in st.problems]


@pytest.mark.parametrize("line", [b"[1, 2]", b"not json", b'{"step": NaN}', b"[" * 100_000,
                                  b'{"step": 1' + b"0" * 5000 + b"}", b"\xff\xfe", b'"x" ' * 10])
def test_garbage_lines_are_bad_lines_not_tracebacks(folder, line):
    append_line(folder, line + b"\n")
    st = folder.read_journal()
    assert sorted(st.records) == [0, 1, 2, 3] and st.bad_lines == [5]


def test_over_long_line_is_refused_without_holding_it(folder):
    append_line(folder, b'{"step": "' + b"x" * (3 << 20) + b'"}\n')
    append_line(folder, json.dumps(forge(folder, 4)))
    st = folder.read_journal()
    assert sorted(st.records) == [0, 1, 2, 3, 4] and st.bad_lines == [5]
    assert "longer than" in st.problems[0].message


def test_status_and_verify_never_write(folder, capsys):
    append_line(folder, json.dumps(forge(folder, 4))[:50].encode())     # a torn last line
    before = snapshot(folder.root)
    assert main(["status", str(folder.root), "--verify"]) == 3
    assert main(["status", str(folder.root), "--json"]) == 3
    assert main(["verify", str(folder.root), "--json"]) == 3
    capsys.readouterr()
    assert snapshot(folder.root) == before
    assert folder.read_journal().torn_tail


def test_symlinks_fifos_and_directories_are_refused_not_followed(folder, tmp_path):
    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"top secret")
    recs = folder.read_journal().records
    # step 0: its EXR is a symbolic link to a file outside with the right checksum
    exr0 = folder.root / recs[0].files[-1].path
    exr0.unlink()
    exr0.symlink_to(secret)
    rec = forge(folder, 0)
    rec["files"][-1]["sha256"] = hashlib.sha256(b"top secret").hexdigest()
    append_line(folder, json.dumps(rec))
    # step 1: a FIFO (a reader that opened it would block forever)
    exr1 = folder.root / recs[1].files[-1].path
    exr1.unlink()
    os.mkfifo(exr1)
    # step 2: a directory where a file should be
    dng2 = folder.root / recs[2].files[0].path
    dng2.unlink()
    dng2.mkdir()
    # step 3: a symbolic link inside the folder (to a file of the same content)
    dng3 = folder.root / recs[3].files[0].path
    (folder.root / "copy.dng").write_bytes(dng3.read_bytes())
    dng3.unlink()
    dng3.symlink_to(folder.root / "copy.dng")
    ver = verify_scan(folder)
    text = [str(p) for p in ver.problems]
    assert ver.corrupt_steps == [0, 1, 2, 3] and ver.steps_intact == 0
    assert "outside the scan folder" in text[0] and "not a regular file" in text[1]
    assert "not a regular file" in text[2] and "symbolic link" in text[3]


def test_a_symlinked_subfolder_is_refused(folder, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    (folder.root / "hdr").rename(elsewhere)
    (folder.root / "hdr").symlink_to(elsewhere)
    ver = verify_scan(folder)
    assert ver.steps_intact == 0 and "outside the scan folder" in str(ver.problems[0])
    with pytest.raises(ScanFolderError, match="not a directory of the scan folder"):
        folder.check_layout()


@pytest.mark.parametrize("doc, expect", [
    ("[1, 2, 3]", "must be a JSON object"),
    ("{", "not valid JSON"),
    ('{"format": "btfrig-scan", "version": 1}', "n_steps: required field is missing"),
    ('{"format": "other"}', "expected 'btfrig-scan'"),
    ('{"format": "btfrig-scan", "version": 7}', "newer than this btfrig"),
])
def test_bad_manifest_is_exit_2_naming_file_and_field(folder, doc, expect, capsys):
    folder.manifest_path.write_text(doc)
    for cmd in (["status", str(folder.root)], ["verify", str(folder.root)], ["rectify", str(folder.root), "--quiet"],
                ["scan", "--resume", str(folder.root), "--quiet"]):
        assert main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert "manifest.json" in err and expect in err and "Traceback" not in err


def test_manifest_fields_are_checked_for_consistency(folder, capsys):
    doc = json.loads(folder.manifest_path.read_text())
    for change, expect in ((lambda d: d.update(n_steps=10), "pairs has 9 entries"),
                           (lambda d: d["pairs"].append([0, 0]), "pairs has 10 entries"),
                           (lambda d: d.update(step_order=[0] * 9), "step_order"),
                           (lambda d: d.update(sample_size_mm=[40.0, 1e300]), "sample_size_mm"),
                           (lambda d: d["view_dirs"][0].__setitem__(0, 120.0), "theta 120.0")):
        bad = json.loads(json.dumps(doc))
        change(bad)
        folder.manifest_path.write_text(json.dumps(bad))
        with pytest.raises(ScanFolderError, match=expect):
            ScanFolder(folder.root).manifest()
    bad = json.loads(json.dumps(doc))
    folder.manifest_path.write_text(json.dumps(bad).replace('"n_steps": 9', '"n_steps": NaN'))
    assert main(["status", str(folder.root)]) == 2
    assert "NaN is not valid JSON" in capsys.readouterr().err


def test_writer_refuses_records_outside_the_schedule(folder):
    rec = forge(folder, 5)
    rec["files"][0]["path"] = "../x.dng"
    with pytest.raises(ScanFolderError, match="refusing"):
        folder.append_record(rec)
    rec = forge(folder, 5)
    rec["t_end"] = float("nan")
    with pytest.raises(ValueError):
        folder.append_record(rec)
    assert sorted(folder.read_journal().records) == [0, 1, 2, 3]


def test_a_step_may_name_another_views_raw_image_of_its_light_and_exposure(folder):
    """A kaleidoscope's shot is one raw image holding every view: a step's raw files may be another
    view's names at the same light and exposure (that one image), never another light's or
    exposure's."""
    man = folder.manifest()
    step = next(i for i, (v, _) in enumerate(man.pairs) if i >= 4 and v != man.pairs[0][0])
    v0 = man.pairs[0][0]
    rec = forge(folder, step)
    l = rec["light_index"]
    shared = [folder.raw_name(v0, l, k) for k in range(2)]
    for p in shared:
        (folder.root / p).write_bytes(p.encode())
    rec["files"][:2] = [{"path": p, "sha256": hashlib.sha256(p.encode()).hexdigest()} for p in shared]
    folder.append_record(dict(rec, step=step))
    assert folder.read_journal().records[step].files[0].path == shared[0]
    for bad in (folder.raw_name(v0, l + 1, 0), folder.raw_name(v0, l, 1)):       # another light; exposure 1 as 0
        other = forge(folder, step)
        other["files"][0] = {"path": bad, "sha256": "0" * 64}
        with pytest.raises(ScanFolderError, match="not the step's files"):
            folder.append_record(other)
