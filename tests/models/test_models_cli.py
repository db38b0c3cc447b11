"""btfrig fit / render / synth / compare on a tiny btf.zarr."""

import argparse
import json

import numpy as np
import pytest
from btfrig.models.synthetic import make_btf

from btfrig import cli
from btfrig.cli import models as cmd
from btfrig.formats.btfzarr import open_btf, write_btf


def run(argv, capsys):
    parser = argparse.ArgumentParser(prog="btfrig")
    cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    code = args.handler(args)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    root = tmp_path_factory.mktemp("scan")
    btf, vd, ld = make_btf(5, 9, 8, 8, seed=3, relief=1.0)
    write_btf(root / "btf.zarr", btf, vd, ld, 0.1)
    return root, btf


def test_registered_in_cli():
    assert "btfrig.cli.models" in cli.COMMAND_MODULES


def test_fit_json_and_model_folder(scan, capsys):
    root, btf = scan
    code, out, _ = run(["fit", str(root), "--method", "pca-rf", "--k", "9", "--json"], capsys)
    assert code == 0
    res = json.loads(out)
    assert res["method"] == "pca-rf" and res["mae_lab"] < 1e-3
    assert res["stored_bytes"] == 4 * (3 * 64 * 10 + 9 * 9) * 5
    assert (root / "models" / "pca-rf" / "model.json").is_file()
    code, out, _ = run(["fit", str(root / "btf.zarr"), "--method", "gmrf", "--clusters", "3"], capsys)
    assert code == 0 and "n/a" in out and "compression 1:" in out


def test_fit_errors(scan, tmp_path, capsys):
    root, _ = scan
    code, _, err = run(["fit", str(tmp_path / "nothing"), "--method", "ptm-rf"], capsys)
    assert code == 2 and "no such btf.zarr" in err
    with pytest.raises(SystemExit) as ei:       # refused by the command line itself (a count of 0)
        run(["fit", str(root), "--method", "pca-rf", "--k", "0"], capsys)
    assert ei.value.code == 2 and "argument --k: 0 is outside" in capsys.readouterr().err


def test_render_exr(scan, tmp_path, capsys):
    import OpenEXR

    root, btf = scan
    run(["fit", str(root), "--method", "ptm-rf", "-o", str(tmp_path / "ptm")], capsys)
    code, out, _ = run(["render", str(tmp_path / "ptm"), "--light", "35,20", "--view", "10,200",
                        "-o", str(tmp_path / "r.exr"), "--json"], capsys)
    assert code == 0
    f = OpenEXR.File(str(tmp_path / "r.exr"))
    px = f.channels()["RGB"].pixels
    assert px.shape == (8, 8, 3) and px.dtype == np.float16 and np.all(np.isfinite(px))
    assert abs(float(px.mean()) - np.mean(json.loads(out)["mean_rgb"])) < 1e-2
    with pytest.raises(SystemExit):
        run(["render", str(tmp_path / "ptm"), "--light", "95,0", "--view", "0,0", "-o", "x.exr"], capsys)


def test_synth_enlarges(scan, tmp_path, capsys):
    root, _ = scan
    run(["fit", str(root), "--method", "car2d", "--clusters", "3", "-o", str(tmp_path / "car")], capsys)
    code, out, _ = run(["synth", str(tmp_path / "car"), "--size", "20x12", "--seed", "4", "-o",
                        str(tmp_path / "syn"), "--json"], capsys)
    assert code == 0
    data = open_btf(tmp_path / "syn" / "btf.zarr")
    assert data.btf.shape == (5, 9, 12, 20, 3) and np.all(np.isfinite(data.btf))
    run(["fit", str(root), "--method", "lpca-btf", "--k", "3", "--clusters", "2", "-o", str(tmp_path / "l")], capsys)
    code, out, _ = run(["synth", str(tmp_path / "l"), "--size", "16x16", "-o", str(tmp_path / "syn2")], capsys)
    assert code == 0 and open_btf(tmp_path / "syn2" / "btf.zarr").btf.shape == (5, 9, 16, 16, 3)


@pytest.mark.slow
def test_compare_writes_tables(scan, tmp_path, capsys):
    root, _ = scan
    code, out, _ = run(["compare", str(root), "--methods", "ptm-rf,pca-rf,pca-btf,car2d", "-o", str(tmp_path / "c"),
                        "--json"], capsys)
    assert code == 0
    res = json.loads(out)
    names = [r["method"] for r in res["methods"]]
    assert names == ["ptm-rf", "pca-rf", "pca-btf", "car2d"]
    pca = res["methods"][1]
    # the reported error is the one of the same fit computed here (k = 8, the Table 3 default)
    from btfrig.models import metrics, registry

    btf = open_btf(root / "btf.zarr")
    rec = registry.fit_method("pca-rf", btf.btf, btf.view_dirs, btf.light_dirs).reconstruct()
    per = metrics.mae_lab_per_view(btf.btf, rec, metrics.default_white(btf.btf))
    assert pca["mae_lab_per_view"] == pytest.approx(per.tolist(), rel=1e-4)
    assert pca["mae_lab"] == pytest.approx(float(per.mean()), rel=1e-4) and pca["mae_lab"] > 0
    md = (tmp_path / "c" / "compare.md").read_text()
    assert "Table 5" in md and "Table 7" in md and "Table 8" in md
    assert (tmp_path / "c" / "mae_per_view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, _, err = run(["compare", str(root), "--methods", "nope"], capsys)
    assert code == 2 and "unknown" in err


def test_fit_rejects_an_option_the_method_does_not_take(scan, capsys):
    root, _ = scan
    code, _, err = run(["fit", str(root), "--method", "pca-rf", "--levels", "3"], capsys)
    assert code == 2 and "not applicable" in err
