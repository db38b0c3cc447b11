"""The layers of docs/architecture.md, enforced: every import in the package (lazy ones inside
functions included) goes downward or stays inside its own package, nothing imports the
un-namespaced folder names, and there is no import cycle between modules."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("core", "formats", "rig", "acquisition", "calibration", "rectify", "models", "sim")

# package prefix -> the package prefixes it may import (besides itself). Mirrors docs/architecture.md.
GROUND = ("btfrig.core",)
FORMATS = GROUND + ("btfrig.formats",)
MAY_IMPORT = {
    "btfrig.core": GROUND,
    "btfrig.formats": FORMATS,
    "btfrig.rig": GROUND,
    "btfrig.models": GROUND,
    "btfrig.calibration": FORMATS + ("btfrig.rig",),
    "btfrig.acquisition": FORMATS + ("btfrig.rig", "btfrig.calibration", "btfrig.models"),
    "btfrig.rectify": FORMATS + ("btfrig.rig", "btfrig.calibration", "btfrig.models"),
    "btfrig.sim": FORMATS + ("btfrig.rig",),
}
# The workflow layer's own parts, lowest first; each may import every layer above and the parts
# its row names. The top (the facade, the demo, the command line) may import everything.
BELOW = tuple(MAY_IMPORT)
WORKFLOW = {
    "btfrig.job": BELOW,
    "btfrig.notify": BELOW,
    "btfrig.runtime": BELOW + ("btfrig.job", "btfrig.notify"),
    "btfrig.scale": BELOW + ("btfrig.job", "btfrig.notify", "btfrig.runtime"),
    "btfrig.calibrating": BELOW + ("btfrig.job", "btfrig.notify", "btfrig.runtime"),
    "btfrig.processing": BELOW + ("btfrig.job", "btfrig.notify", "btfrig.runtime", "btfrig.scale",
                                  "btfrig.calibrating"),
    "btfrig.scanning": BELOW + ("btfrig.job", "btfrig.notify", "btfrig.runtime", "btfrig.scale",
                                "btfrig.calibrating", "btfrig.processing"),
    "btfrig.study": BELOW + ("btfrig.job", "btfrig.notify", "btfrig.runtime", "btfrig.scale", "btfrig.calibrating",
                             "btfrig.processing", "btfrig.scanning"),
    "btfrig": ("btfrig",),          # btfrig.api, btfrig.demo, btfrig.cli: everything
}
MAY_IMPORT.update(WORKFLOW)
# third-party imports a layer may use beyond the standard library (None: any)
THIRD_PARTY = {"btfrig.models": {"numpy", "scipy", "threadpoolctl"}}


def module_files():
    for folder in ("btfrig",) + FOLDERS:
        for path in sorted(p for p in (ROOT / folder).rglob("*.py")
                           if folder != "btfrig" or p.relative_to(ROOT / folder).parts[0] not in FOLDERS):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join(parts if parts[0] == "btfrig" else ["btfrig", *parts])
            yield name, path


def imports_of(path: Path, name: str, is_pkg: bool) -> list[tuple[int, str]]:
    out = []
    pkg = name if is_pkg else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            if mod != "btfrig":     # `from btfrig import scanning`: an edge to btfrig.scanning only
                out.append((node.lineno, mod))
            # `from btfrig.x import y` where y is a module: an edge to btfrig.x.y too
            out += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
    return out


def layer_of(name: str) -> str:
    for prefix in sorted(MAY_IMPORT, key=len, reverse=True):
        if name == prefix or name.startswith(prefix + "."):
            return prefix
    raise AssertionError(name)


MODULES = dict(module_files())


def test_every_import_goes_down_the_layers():
    bad = []
    for name, path in MODULES.items():
        layer = layer_of(name)
        allowed = (layer,) + MAY_IMPORT[layer]
        for line, mod in imports_of(path, name, path.name == "__init__.py"):
            top = mod.split(".")[0]
            where = f"{path.relative_to(ROOT)}:{line}"
            if top in FOLDERS:
                bad.append(f"{where}: imports {mod!r}; the installed name is 'btfrig.{mod}'")
            elif top == "btfrig":
                if mod == "btfrig" or mod in ("btfrig.__version__",):
                    if layer != "btfrig":
                        bad.append(f"{where}: {layer} imports the facade 'btfrig'")
                    continue
                if mod not in MODULES and mod.rpartition(".")[0] in MODULES:
                    mod = mod.rpartition(".")[0]   # `from btfrig.x import some_name`
                target = layer_of(mod)
                if layer != "btfrig" and target not in allowed:
                    bad.append(f"{where}: {layer} may not import {mod} ({target})")
            elif layer in THIRD_PARTY and top not in sys.stdlib_module_names and top != "__future__":
                if top not in THIRD_PARTY[layer]:
                    bad.append(f"{where}: {layer} may use only {sorted(THIRD_PARTY[layer])}, imports {mod!r}")
    assert not bad, "\n".join(bad)


def test_no_import_cycles_between_modules():
    graph = {}
    for name, path in MODULES.items():
        deps = set()
        for _, mod in imports_of(path, name, path.name == "__init__.py"):
            while mod and mod not in MODULES:
                mod = mod.rpartition(".")[0]
            if mod and mod != name and not name.startswith(mod + ".") and mod != "btfrig":
                deps.add(mod)
        graph[name] = deps
    # Tarjan's strongly connected components
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    assert not sccs, f"import cycles: {sccs}"


def test_the_layer_table_covers_every_module():
    assert len(MODULES) > 60
    for name in MODULES:
        assert layer_of(name) in MAY_IMPORT


@pytest.mark.parametrize("bad", ["import rig.config", "from sim.scene import Scene"])
def test_the_walk_sees_an_unnamespaced_import(bad, tmp_path):
    p = tmp_path / "m.py"
    p.write_text(f"def f():\n    {bad}\n")
    mods = [m for _, m in imports_of(p, "btfrig.x.m", False)]
    assert mods[0].split(".")[0] in FOLDERS


def test_the_checkout_is_the_package_tree():
    """btfrig/ holds a link to each layer's folder, so btfrig.<layer> is the folder itself for the
    interpreter and for any tool that reads files (no package path added at run time)."""
    import btfrig

    assert btfrig.__path__ == [str(ROOT / "btfrig")]
    for folder in FOLDERS:
        link = ROOT / "btfrig" / folder
        assert link.is_symlink() and link.resolve() == (ROOT / folder).resolve(), folder
    init = (ROOT / "btfrig" / "__init__.py").read_text()
    assert "__path__" not in init.replace("btfrig.__path__", "")


def test_a_static_analyser_resolves_the_layers_from_the_checkout():
    """jedi (which reads files, and imports nothing) follows ``btfrig.rig.grbl`` and
    ``btfrig.core.io`` to the files in the checkout's top-level folders."""
    import jedi     # a dev dependency

    project = jedi.Project(str(ROOT), smart_sys_path=True)
    cases = [("from btfrig.rig.grbl import GrblGantry\nGrblGantry", 2, 3, "rig/grbl.py"),
             ("import btfrig.core.io\nbtfrig.core.io.write_json_atomic", 2, 20, "core/io.py"),
             ("from btfrig.formats.scan import ScanFolder\nScanFolder", 2, 3, "formats/scan.py"),
             ("from btfrig.models.pca_rf import reflectance_grams\nreflectance_grams", 2, 3, "models/pca_rf.py")]
    for src, line, col, want in cases:
        found = jedi.Script(src, path=str(ROOT / "probe.py"), project=project).goto(line, col, follow_imports=True)
        assert found, src
        path = found[0].module_path
        assert path is not None and Path(path).resolve() == (ROOT / want).resolve(), (src, path)


def test_importing_any_module_has_no_side_effects():
    """Importing btfrig's modules installs no signal handler, chooses no matplotlib backend and
    imports no pyplot (a library caller's own settings stay theirs); the command line installs its
    handlers when it runs (:func:`btfrig.cli.program`)."""
    import json
    import subprocess

    names = sorted(n for n in MODULES if not n.endswith("__main__") and n != "btfrig.sim.gl_worker")
    probe = (
        "import importlib, json, signal, sys\n"
        "before = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGHUP)]\n"
        f"for n in {names!r}:\n"
        "    importlib.import_module(n)\n"
        "after = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGHUP)]\n"
        "import matplotlib\n"
        "print(json.dumps({'signals': before == after, 'backend': matplotlib.rcParams._get_backend_or_none(),\n"
        "                  'pyplot': 'matplotlib.pyplot' in sys.modules}))\n")
    env = {k: v for k, v in __import__("os").environ.items() if k != "MPLBACKEND"}
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=240, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"signals": True, "backend": None, "pyplot": False}
