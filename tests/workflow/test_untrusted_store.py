"""btf.zarr, model folders and their readers under hostile edits: every file of a store is read
with the checked open (no link followed, a FIFO or device refused without blocking, bounded
sizes), the metadata is typed before use, shapes are compared with the manifest before any digest,
the root attributes are sealed, and an undecodable chunk is an error naming it (exit 2 / a verify
problem), never a traceback, a hang or unbounded memory."""

import json
import os
import shutil
import threading

import numpy as np
import pytest

from btfrig import processing
from btfrig.cli import main
from btfrig.formats.btfzarr import BTFFormatError, open_btf


@pytest.fixture
def folder(scan_copy):
    """A private copy of the session's finished scan (tests/conftest.py)."""
    return scan_copy


def verify_json(folder, capsys):
    code = main(["verify", str(folder.root), "--json"])
    return code, json.loads(capsys.readouterr().out)


def returns_within(fn, seconds=20.0):
    """fn() run in a thread: (finished, its result or exception)."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    return not t.is_alive(), out.get("error", out.get("value"))


def chunk(folder, rel="btf/c/0/0/0/0/0"):
    return folder.btf_path / rel


@pytest.mark.parametrize("where", ["zarr.json", "btf/zarr.json", "btf/c/0/0/0/0/0"])
def test_a_fifo_in_the_store_is_refused_without_blocking(folder, where, capsys):
    p = folder.btf_path / where
    p.unlink()
    os.mkfifo(p)
    finished, result = returns_within(lambda: open_btf(folder.btf_path))
    assert finished, "opening the store blocked on a FIFO"
    assert isinstance(result, BTFFormatError) and "FIFO" in str(result), result
    finished, result = returns_within(lambda: verify_json(folder, capsys))
    assert finished and result[0] == 3
    assert any("FIFO" in p for p in result[1]["problems"]), result[1]["problems"]


@pytest.mark.parametrize("target", ["/dev/zero", "outside"])
def test_a_chunk_linked_elsewhere_is_refused_not_followed(folder, tmp_path, target, capsys):
    if target == "outside":
        target = tmp_path / "outside-chunk"
        shutil.copy(chunk(folder), target)
    chunk(folder).unlink()
    chunk(folder).symlink_to(target)
    with pytest.raises(BTFFormatError, match="is a symbolic link"):
        open_btf(folder.btf_path)
    assert main(["fit", str(folder.root), "--method", "pca-rf", "--k", "2", "--json"]) == 2
    assert "is a symbolic link" in capsys.readouterr().err
    code, rep = verify_json(folder, capsys)
    assert code == 3 and any("symbolic link" in p for p in rep["problems"])


def test_an_array_folder_linked_elsewhere_is_refused(folder, tmp_path):
    shutil.move(folder.btf_path / "valid", tmp_path / "valid")
    (folder.btf_path / "valid").symlink_to(tmp_path / "valid")
    with pytest.raises(BTFFormatError, match="valid.*is a symbolic link"):
        open_btf(folder.btf_path)


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_an_undecodable_chunk_is_named_by_verify_fit_and_rechunk(folder, damage, capsys):
    data = chunk(folder).read_bytes()
    chunk(folder).write_bytes(data[: len(data) // 2] if damage == "truncated" else b"\x00garbage" * 20)
    code, rep = verify_json(folder, capsys)            # a JSON document on stdout, not a traceback
    assert code == 3 and any("btf/c/0/0/0/0/0: a chunk cannot be decoded" in p for p in rep["problems"]), rep
    assert main(["fit", str(folder.root), "--method", "pca-rf", "--k", "2"]) == 2
    assert "btf/c/0/0/0/0/0: a chunk cannot be decoded" in capsys.readouterr().err
    assert main(["rechunk", str(folder.root), "--for", "pixelwise", "--quiet"]) == 2
    assert "btf/c/0/0/0/0/0: a chunk cannot be decoded" in capsys.readouterr().err


def edit_json(path, fn):
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("key,value", [("units", "watts per steradian"), ("pixel_pitch_mm", 0.25),
                                       ("sample_size_mm", [41.0, 40.0]), ("chunking", {"layout": "images"}),
                                       ("camera_model", {"edited": True}), ("registration", [])])
def test_an_edited_root_attribute_is_caught_by_verify(folder, key, value, capsys):
    edit_json(folder.btf_path / "zarr.json", lambda d: d["attributes"].__setitem__(key, value))
    code, rep = verify_json(folder, capsys)
    assert code == 3 and not rep["btf"]["sealed"]
    assert any("attribute digest mismatch" in p for p in rep["problems"]), rep["problems"]


def test_a_store_sealed_before_the_attribute_digest_still_verifies(folder, capsys):
    edit_json(folder.btf_path / "zarr.json", lambda d: d["attributes"].pop("attrs_sha256"))
    code, rep = verify_json(folder, capsys)
    assert code == 0 and rep["btf"]["sealed"], rep["problems"]


@pytest.mark.parametrize("edit", [
    lambda d: d["attributes"].__setitem__("pixel_pitch_mm", "wide"),
    lambda d: d["attributes"].__setitem__("chunking", "images"),
    lambda d: d["attributes"].__setitem__("version", "one"),
    lambda d: d["attributes"].__setitem__("sample_size_mm", [40.0]),
    lambda d: d["attributes"].__setitem__("registration", [1, 2]),
    lambda d: d["attributes"].__setitem__("pixel_pitch_mm", float("inf")),
], ids=["pitch", "chunking", "version", "sample", "registration", "inf-pitch"])
def test_attributes_of_the_wrong_type_are_refused_by_name(folder, edit, capsys):
    text = json.loads((folder.btf_path / "zarr.json").read_text())
    edit(text)
    (folder.btf_path / "zarr.json").write_text(json.dumps(text))
    with pytest.raises(BTFFormatError, match="attribute '"):
        open_btf(folder.btf_path)
    assert main(["fit", str(folder.root), "--method", "pca-rf", "--k", "2"]) == 2
    assert "attribute '" in capsys.readouterr().err


@pytest.mark.parametrize("dtype", ["int8", "float64", "bool"])
def test_an_edited_dtype_is_refused(folder, dtype, capsys):
    edit_json(folder.btf_path / "btf" / "zarr.json", lambda d: d.__setitem__("data_type", dtype))
    with pytest.raises(BTFFormatError, match="dtype"):
        open_btf(folder.btf_path)
    code, rep = verify_json(folder, capsys)
    assert code == 3 and any("dtype" in p for p in rep["problems"])


def test_verify_compares_the_shape_with_the_manifest_before_any_digest(folder, capsys, monkeypatch):
    def no_digest(*a, **k):
        raise AssertionError("a digest was computed for a store of the wrong shape")

    monkeypatch.setattr(processing.verify, "values_digest", no_digest)
    monkeypatch.setattr(processing.verify, "content_digest", no_digest)
    for name, shape in (("btf", [2, 2, 2000, 2000, 3]), ("valid", [2, 2, 2000, 2000])):
        edit_json(folder.btf_path / name / "zarr.json", lambda d: d.__setitem__("shape", shape))
    code, rep = verify_json(folder, capsys)
    assert code == 3 and any("(2, 2, 2000, 2000, 3)" in p and "this scan's is (2, 2, 8, 8, 3)" in p
                             for p in rep["problems"]), rep["problems"]


def test_a_zstd_chunk_declaring_a_huge_size_is_refused_before_decoding(folder):
    data = chunk(folder).read_bytes()
    assert data[:4] == b"\x28\xb5\x2f\xfd"
    # frame header: 8-byte content size, single segment
    chunk(folder).write_bytes(data[:4] + bytes([0xE0]) + (1 << 40).to_bytes(8, "little") + data[5:])
    with pytest.raises(BTFFormatError, match="declares 1099511627776 bytes decoded.*refused before decoding"):
        open_btf(folder.btf_path)


# -- model folders -------------------------------------------------------------------------------
def model(folder):
    return folder.root / "models" / "pca-rf"


@pytest.mark.parametrize("name", ["model.json", "params.npz"])
def test_a_model_file_linked_outside_is_refused_not_followed(folder, tmp_path, name, capsys):
    from btfrig.models.base import ModelError, read_model_folder

    shutil.move(model(folder) / name, tmp_path / name)
    (model(folder) / name).symlink_to(tmp_path / name)
    with pytest.raises(ModelError, match="is a symbolic link"):
        read_model_folder(model(folder))
    code, rep = verify_json(folder, capsys)
    assert code == 3 and any("symbolic link" in p for p in rep["problems"])


def test_a_model_json_fifo_is_refused_without_blocking(folder):
    from btfrig.models.base import ModelError, read_model_folder

    (model(folder) / "model.json").unlink()
    os.mkfifo(model(folder) / "model.json")
    finished, result = returns_within(lambda: read_model_folder(model(folder)))
    assert finished and isinstance(result, ModelError) and "FIFO" in str(result)


@pytest.mark.parametrize("edit,named", [({"meta": 5}, "field 'meta' is a int"), ({"method": [1]}, "unknown method"),
                                        ({"meta": {"quantisation": 3}}, "meta.quantisation")])
def test_render_refuses_a_model_json_of_the_wrong_types_by_name(folder, edit, named, tmp_path, capsys):
    edit_json(model(folder) / "model.json", lambda d: d.update(edit))
    argv = ["render", str(model(folder)), "--light", "20,45", "--view", "10,0", "-o", str(tmp_path / "r.exr")]
    assert main(argv) == 2
    assert named in capsys.readouterr().err


def test_a_model_folder_linked_from_models_is_reported_not_followed(folder, tmp_path, capsys):
    shutil.move(model(folder), tmp_path / "elsewhere")
    model(folder).symlink_to(tmp_path / "elsewhere")
    code, rep = verify_json(folder, capsys)
    assert code == 3 and any("a symbolic link in models/" in p for p in rep["problems"])


def test_params_declaring_more_than_they_hold_are_refused_before_numpy_allocates(folder):
    import io
    import zipfile

    from btfrig.models.base import ModelError, read_model_folder

    npz = model(folder) / "params.npz"
    with zipfile.ZipFile(npz) as z:
        members = {n: z.read(n) for n in z.namelist()}
    name = next(n for n in members if n.startswith("p:"))
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (1 << 20, 1 << 16)})
    members[name] = buf.getvalue() + b"\0" * 64
    with zipfile.ZipFile(npz, "w") as z:
        for n, d in members.items():
            z.writestr(n, d)
    with pytest.raises(ModelError, match="declares .* but holds"):
        read_model_folder(model(folder))


def test_a_file_or_fifo_in_models_is_reported_not_ignored(folder, capsys):
    """models/ holds a folder per model; anything else there (a model's files copied in flat, a
    FIFO) is named by verify rather than skipped, without being opened. Hidden entries are an
    interrupted replacement's, which the next fit repairs."""
    code, rep = verify_json(folder, capsys)
    assert code == 0 and rep["problems"] == []
    (model(folder).parent / "params.npz").write_bytes(b"not a folder")
    os.mkfifo(model(folder).parent / "pipe")
    (model(folder).parent / ".m.swap").write_bytes(b"")
    finished, result = returns_within(lambda: verify_json(folder, capsys))
    assert finished, "verify opened the FIFO"
    code, rep = result
    named = [p for p in rep["problems"] if "in models/, not a model folder" in p]
    assert code == 3 and len(named) == 2, rep["problems"]
    assert any("params.npz: a regular file" in p for p in named) and any("pipe: a FIFO" in p for p in named)
