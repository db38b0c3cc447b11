import os
import sys

# Byte code: with PYTHONDONTWRITEBYTECODE set (some machines set it for every shell) every Python
# process of the suite (each CLI subprocess, each xdist worker) compiled every module it imported
# from source again: about 2 s of CPU per process start, a third of a scan test's time. The suite
# writes byte code (into the checkout's and the venv's __pycache__, as Python does by default);
# tests that must not write it (strace of a hostile folder) set the variable for their own
# subprocesses.
if sys.dont_write_bytecode or os.environ.get("PYTHONDONTWRITEBYTECODE"):
    sys.dont_write_bytecode = False
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

# One BLAS/OpenMP thread per process: the suite runs two workers on two cores, each starting
# subprocesses; OpenBLAS's default of a thread per core oversubscribes them, and its threads spin
# while they wait (a 64 x 64 product took 93 ms instead of 3.6 ms on a loaded machine). Set
# before numpy is imported; a variable already set is kept.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# A pytest plugin imports numpy before this file runs, so in the process that runs the tests
# without xdist (`-n 0`) OpenBLAS has already started its threads: limit them at run time too.
# Without it the in-process demo calibration (two BLAS threads) and its resumed copy in
# subprocesses (one) differ in the last digit of their solved files.
if "numpy" in sys.modules:
    import threadpoolctl

    threadpoolctl.threadpool_limits(1)

import numpy as np
import pytest
from btfrig.acquisition.schedule import Schedule
from btfrig.sim.scene import Scene

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def merged(base: dict, /, **changes) -> dict:
    """``base`` with ``changes`` applied: a dict value is merged into the table of that name (so a
    test states only what its scene or schedule does differently), anything else replaces."""
    out = dict(base)
    for k, v in changes.items():
        out[k] = merged(out[k], **v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


#: The quick scene of the tests: 240 x 240 px camera, the standard board seen from 600 mm.
def chain_doc(cfg) -> dict:
    """A rig config's chain as an editable mapping (what ``rig_config_from_dict`` reads back)."""
    return cfg.chain.model_dump(mode="json")


def joint_of(doc: dict, name: str) -> dict:
    """The ``[[joints]]`` entry named ``name`` of a chain mapping."""
    return next(j for j in doc["joints"] if j["name"] == name)


SMALL_SCENE = {
    "name": "test-small", "seed": 3,
    "effects": ["specular", "sensor_noise", "saturation"],
    "sample": {"size_mm": [40.0, 40.0], "material": {
        "specular": 0.15, "roughness": 0.3,
        "diffuse": {"kind": "blobs", "base": [0.6, 0.45, 0.3], "alt": [0.2, 0.3, 0.5], "scale_mm": 6.0}}},
    "camera": {"resolution": [240, 240], "focal_px": 1400.0, "distance_mm": 600.0},
}
#: The scene of the jobs on the emulated rig: a 96 px camera, a checker texture.
SIM_SCENE = {
    "name": "small", "seed": 5, "effects": ["specular", "sensor_noise", "saturation"],
    "sample": {"material": {"diffuse": {"kind": "checker", "scale_mm": 7.0}}},
    "camera": {"resolution": [96, 96], "focal_px": 540.0, "distance_mm": 600.0},
}


def rings(theta_deg, n_phi, phi0_deg: float | None = None) -> dict:
    """A ``rings`` direction set: ``n_phi[i]`` azimuths at elevation ``theta_deg[i]``."""
    d = {"kind": "rings", "theta_deg": [float(t) for t in theta_deg], "n_phi": list(n_phi)}
    return d if phi0_deg is None else {**d, "phi0_deg": float(phi0_deg)}


def schedule_doc(name: str, views: dict, lights: dict, bracket_s=(0.02, 0.08), resolution_px: int = 8,
                 **extra) -> dict:
    """A schedule: its direction sets, a fixed bracket and a float32 output grid."""
    return {"name": name, "views": views, "lights": lights, "exposure": {"bracket_s": list(bracket_s)},
            "output": {"resolution_px": resolution_px, "dtype": "float32"}, **extra}


#: The schedule of :func:`small_schedule`: 3 views x 3 lights, three exposures, a 16 px grid.
SMALL_SCHEDULE = schedule_doc("test-3x3", rings([0.0, 40.0], [1, 2]), rings([7.5, 45.0], [1, 2], 30.0),
                              bracket_s=(0.01, 0.04, 0.16), resolution_px=16)


def toml_text(doc: dict, _prefix: str = "") -> str:
    """``doc`` as TOML: nested dicts are tables, every other value a number, string, boolean or
    list of them (their JSON form is TOML's too)."""
    import json

    plain = [f"{k} = {json.dumps(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    tables = [toml_text(v, f"{_prefix}{k}.") for k, v in doc.items() if isinstance(v, dict)]
    head = f"[{_prefix[:-1]}]\n" if _prefix and plain else ""
    return head + "".join(line + "\n" for line in plain) + "".join(tables)


@pytest.fixture
def small_scene() -> Scene:
    """A quick scene: 240 x 240 px camera, the standard board seen from 600 mm."""
    return Scene.model_validate(SMALL_SCENE)


def kaleidoscope_camera(resolution_px: int, focal_px: float, supersample: int):
    """NewYork03's simulated kaleidoscope camera (sim/kaleidoscope.py) at a square ``resolution_px``
    and ``focal_px``, on a flat sample of smooth two-colour blobs (a texture that shows where each
    view's region falls)."""
    from btfrig.rig.config import load_rig_config
    from btfrig.sim.kaleidoscope import KaleidoscopeCamera

    d = load_rig_config(ROOT / "configs" / "seed" / "newyork03-rig.toml").chain.camera_arrays[0].directions
    scene = Scene.model_validate({
        "name": "kaleidoscope", "effects": [], "camera": {"resolution": [resolution_px, resolution_px],
                                                          "focal_px": focal_px},
        "sample": {"material": {"diffuse": {"kind": "blobs", "scale_mm": 12.0, "base": [0.7, 0.5, 0.3],
                                            "alt": [0.2, 0.3, 0.5]}}}})
    return KaleidoscopeCamera(scene, d, supersample=supersample)


@pytest.fixture
def small_schedule() -> Schedule:
    return Schedule.model_validate(SMALL_SCHEDULE)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def demo_calibration(tmp_path_factory):
    """One calibration of the demo job's simulated rig for the whole session, made by
    ``btfrig calibrate rig JOB --out ROOT --json`` (the demo reuses it: the rig is unchanged):
    (job, calibration root, folder, the command's JSON document)."""
    import contextlib
    import io
    import json
    from pathlib import Path

    from btfrig.cli import main
    from btfrig.job import load_job

    job_path = ROOT / "configs" / "demo-scan.toml"
    root = tmp_path_factory.mktemp("calib")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["calibrate", "rig", str(job_path), "--out", str(root), "--json"]) == 0
    doc = json.loads(out.getvalue())          # the whole of stdout is one document
    return load_job(job_path), root, Path(doc["folder"]), doc


@pytest.fixture(scope="session")
def demo_run(demo_calibration, tmp_path_factory):
    """One ``btfrig demo --out OUT --json --calib-root ROOT`` on the session's calibration (the
    9 x 9 demo through the device rig: scan, rectification with its uncertainty, fit, report),
    shared by the tests that check what it made; they read it, none changes it:
    (output folder, the command's JSON document)."""
    import contextlib
    import io
    import json

    from btfrig.cli import main

    _, root, _, _ = demo_calibration
    out = tmp_path_factory.mktemp("demo") / "demo"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(["demo", "--out", str(out), "--json", "--calib-root", str(root)]) == 0
    return out, json.loads(stdout.getvalue())          # the JSON document alone on stdout


# -- property-based fuzzing and the long soak (opt-in) -------------------------------------------
# `uv run pytest` runs every fuzzer at a CI size (a few hundred cases per parser, seconds in all);
# `uv run pytest --soak` multiplies the cases by BTFRIG_SOAK_FACTOR (default 100) and also runs
# the tests marked `soak` (the long simulated night). The cases each fuzzer ran are printed at
# the end of the session.
import collections  # noqa: E402
import os  # noqa: E402
import tracemalloc  # noqa: E402

FUZZ_CASES: collections.Counter = collections.Counter()
_SOAK = {"on": False}


def pytest_addoption(parser):
    parser.addoption("--soak", action="store_true", default=False,
                     help="long runs: fuzzers x BTFRIG_SOAK_FACTOR (default 100) and the tests marked soak")


def pytest_configure(config):
    _SOAK["on"] = bool(config.getoption("--soak"))
    config.addinivalue_line("markers", "soak: long run (a simulated night); only with --soak")


def _shared_fixture_keys(item) -> set:
    """What ``item`` shares with other tests through a fixture of ours (defined under tests/):
    the name of each session-scoped one, module and name of a module-scoped one, and the xdist_group
    a test file names itself."""
    info = getattr(item, "_fixtureinfo", None)
    keys = {("group", str(m.args[0] if m.args else m.kwargs.get("name", "default")))
            for m in item.iter_markers("xdist_group")}
    for defs in (info.name2fixturedefs.values() if info else ()):
        d = defs[-1]
        if not str(d.baseid).startswith("tests"):
            continue
        if d.scope == "session":
            keys.add(("session", d.argname))
        elif d.scope == "module":
            keys.add(("module", f"{item.module.__name__}.{d.argname}"))
    return keys


def _xdist_groups(items) -> None:
    """Tests that share a session- or module-scoped fixture of ours run in one xdist group, so the
    fixture is made once in the run, not once per worker (pytest-xdist makes such a fixture in
    every worker that runs a test using it). Tests joined by any shared fixture form one group
    (a module fixture built on the session's demo calibration joins that module to its group);
    tests sharing nothing stay free to run on either worker."""
    parent: dict = {}

    def find(k):
        while parent.setdefault(k, k) != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    keys = {}
    for item in items:
        ks = keys[item.nodeid] = _shared_fixture_keys(item)
        ks = sorted(ks)
        for k in ks[:1]:
            find(k)
        for k in ks[1:]:
            parent[find(k)] = find(ks[0])
    members: dict = collections.defaultdict(set)
    for k in list(parent):
        members[find(k)].add(k)

    def name(root) -> str:
        ks = members[root]
        explicit = sorted(n for kind, n in ks if kind == "group")
        if explicit:
            return "_".join(explicit)
        sessions = sorted(n for kind, n in ks if kind == "session")
        if sessions:
            return "session:" + "+".join(sessions)
        return "+".join(sorted(n for kind, n in ks))

    for item in items:
        if keys[item.nodeid]:
            item.add_marker(pytest.mark.xdist_group(name(find(next(iter(keys[item.nodeid]))))))


#: Seconds a session fixture adds to the timeout of each test using it (the first one makes it):
#: the demo calibration (about 35 s of CPU: 26 board poses, the white reference, the LEDs) takes
#: 1.5-3 minutes on an idle 2-core machine and over 5 minutes at a load average of 15-25; the demo
#: run on it (81 steps, 243 frames, rectification, fit, report) about as long again.
SESSION_FIXTURE_TIMEOUT_S = {"demo_calibration": 900, "demo_run": 900}


def _session_fixture_timeouts(config, items) -> None:
    """A test that uses a costly session fixture gets that fixture's time on top of its own
    timeout (pytest-timeout counts the fixture's setup in the test that makes it)."""
    default = float(config.getini("timeout") or 0)      # pytest-timeout's ini value (pyproject.toml)
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        extra = sum(t for n, t in SESSION_FIXTURE_TIMEOUT_S.items() if n in names)
        if not extra:
            continue
        mark = item.get_closest_marker("timeout")
        base = float(mark.args[0]) if mark is not None and mark.args else default
        if base > 0:                       # 0: no timeout (--soak) stays none
            item.add_marker(pytest.mark.timeout(base + extra))


#: The cost a slow test counts for in the scheduling order, in quick tests.
SLOW_WEIGHT = 20


def _heaviest_first(items) -> None:
    """Order the work units of `--dist loadgroup` (an xdist group, or a test of none) heaviest
    first, each unit's tests in their order: a worker takes the next unit when it is nearly done,
    so the long end-to-end tests start early and the quick ones fill in at the end (longest
    processing time first), instead of a long test collected last leaving one worker alone.
    pyproject.toml passes --no-loadscope-reorder, xdist's own order by number of tests."""
    units: dict = {}
    for item in items:
        marks = sorted({str(m.args[0] if m.args else m.kwargs.get("name", "default"))
                        for m in item.iter_markers("xdist_group")})
        units.setdefault("_".join(marks) if marks else item.nodeid, []).append(item)
    cost = {u: sum(SLOW_WEIGHT if "slow" in i.keywords else 1 for i in its) for u, its in units.items()}
    items[:] = [i for u in sorted(units, key=lambda u: -cost[u]) for i in units[u]]


@pytest.hookimpl(trylast=True)       # after pytest's own reordering by fixture scope
def pytest_collection_modifyitems(config, items):
    _xdist_groups(items)
    if config.getoption("--soak"):
        for item in items:                 # long runs are not bounded by the per-test timeout
            if "soak" in item.keywords or "fuzz" in item.nodeid:
                item.add_marker(pytest.mark.timeout(0))
    else:
        keep = [i for i in items if "soak" not in i.keywords]
        if len(keep) != len(items):
            config.hook.pytest_deselected(items=[i for i in items if "soak" in i.keywords])
            items[:] = keep
    _session_fixture_timeouts(config, items)
    _heaviest_first(items)


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:           # an xdist worker: its counts go to the controller
        workeroutput["fuzz_cases"] = dict(FUZZ_CASES)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    FUZZ_CASES.update(getattr(node, "workeroutput", {}).get("fuzz_cases", {}))


def pytest_terminal_summary(terminalreporter):
    if FUZZ_CASES:
        terminalreporter.write_sep("-", f"fuzz cases per parser ({'soak' if _SOAK['on'] else 'CI size'})")
        for name, n in sorted(FUZZ_CASES.items()):
            terminalreporter.write_line(f"{name:40s} {n:8d}")


def soak_factor() -> int:
    return int(os.environ.get("BTFRIG_SOAK_FACTOR", "100")) if _SOAK["on"] else 1


def fuzz_settings(n_ci: int, soak: int | None = None, **kw):
    """Hypothesis settings for a fuzzer: ``n_ci`` cases in CI, x the soak factor with --soak (x
    ``soak`` for the fuzzers whose cases write and decode files: the importers, calibration
    folders, btf.zarr metadata take 10x)."""
    from hypothesis import HealthCheck, settings

    factor = soak_factor() if soak is None or not _SOAK["on"] else soak
    return settings(max_examples=n_ci * factor, deadline=None, database=None, derandomize=not _SOAK["on"],
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture],
                    **kw)


def parses_or_refuses(name: str, fn, *args, max_bytes: int | None = None, **kw):
    """The fuzz contract: ``fn(*args)`` returns a value or raises a BtfrigError (a clear message,
    never another exception: no traceback); with ``max_bytes`` its Python allocations stay below
    that (bounded memory). Returns ("value", v) or ("error", exc) and counts the case."""
    from btfrig.core.errors import BtfrigError

    FUZZ_CASES[name] += 1
    if max_bytes is not None:
        tracemalloc.start()
    try:
        try:
            out = ("value", fn(*args, **kw))
        except BtfrigError as exc:
            assert str(exc), f"{name}: an error without a message"
            out = ("error", exc)
        if max_bytes is not None:
            _, peak = tracemalloc.get_traced_memory()
            assert peak <= max_bytes, f"{name}: {peak} bytes allocated for one input (bound {max_bytes})"
    finally:
        if max_bytes is not None:
            tracemalloc.stop()
    return out


def json_values():
    """Any JSON/TOML-like value, the awkward ones included (NaN, infinities, huge integers, long
    strings, booleans where numbers go, deep lists)."""
    from hypothesis import strategies as st

    scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                        st.sampled_from([0, -1, 1, 2**31, 2**63, 10**30]),
                        st.floats(allow_nan=True, allow_infinity=True),
                        st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, -0.0, 5e-324]),
                        st.text(max_size=30), st.sampled_from(["", "x" * 5000, "../../etc/passwd", "/dev/zero"]))
    flat = st.one_of(st.lists(scalars, max_size=3), st.dictionaries(st.text(max_size=8), scalars, max_size=3))
    return st.one_of(scalars, flat, st.lists(flat, max_size=2))


def mutated_doc(doc):
    """A deep copy of ``doc`` (a parsed config, manifest or record) with one to four edits: a
    value replaced by any value, a key deleted, or a key added, anywhere in the tree."""
    import copy

    from hypothesis import strategies as st

    @st.composite
    def strategy(draw):
        out = copy.deepcopy(doc)
        for _ in range(draw(st.integers(1, 4))):
            parent, key = None, None
            node = out
            while isinstance(node, (dict, list)) and node and draw(st.integers(0, 3)) > 0:
                keys = sorted(node) if isinstance(node, dict) else list(range(len(node)))
                parent, key = node, draw(st.sampled_from(keys))
                node = node[key]
            action = draw(st.sampled_from(["replace", "delete", "add"]))
            if action == "add" and isinstance(node, dict):
                node[draw(st.text(max_size=12))] = draw(json_values())
            elif action == "add" and isinstance(node, list):
                node.append(draw(json_values()))
            elif action == "delete" and parent is not None:
                del parent[key]
            elif parent is not None:
                parent[key] = draw(json_values())
            else:
                out = draw(json_values())
        return out

    return strategy()


def mutated_bytes(valid, ops=("set", "flip", "drop", "insert", "cut", "word", "dup", "newline"), max_ops: int = 6,
                  min_ops: int = 0):
    """One of ``valid`` (bytes) with up to ``max_ops`` edits of the kinds in ``ops``: a byte set or
    a bit flipped, a byte dropped or inserted, the rest cut off, a 32-bit field set to a large
    value (an offset, a size, a count), a slice repeated, a line end inserted: the faults a
    serial line or a damaged file really shows."""
    from hypothesis import strategies as st

    def apply(data: bytes, edits) -> bytes:
        b = bytearray(data)
        for kind, pos, val in edits:
            if not b and kind != "insert":
                break
            i = pos % (len(b) + 1) if kind == "insert" else pos % len(b)
            if kind == "set":
                b[i] = val
            elif kind == "flip":
                b[i] ^= 1 << (val % 8)
            elif kind == "drop":
                del b[i]
            elif kind == "insert":
                b.insert(i, val)
            elif kind == "cut":
                del b[i:]
            elif kind == "word":
                b[i:i + 4] = ((val * 2654435761) & 0xFFFFFFFF).to_bytes(4, "little")
            elif kind == "dup":
                b[i:i] = b[i:i + val]
            elif kind == "newline":
                b.insert(i, 10)
        return bytes(b)

    edits = st.lists(st.tuples(st.sampled_from(list(ops)), st.integers(0, 1 << 20), st.integers(0, 255)),
                     min_size=min_ops, max_size=max_ops)
    return st.builds(apply, st.sampled_from(list(valid)), edits)


#: The ordering search's budget of a :func:`sim_job` (the job default, 3 s of work, is for a night:
#: on these jobs of 2-12 steps the search keeps kicking a path it cannot improve, 2.3 s of CPU for
#: the 12-step plan 0.2 s also finds, the same estimate to the millisecond).
SIM_PLAN_BUDGET_S = 0.2


def sim_job(d, *, schedule: dict | None = None, scene: dict | None = None, executor: dict | str | None = None,
            timing: dict | None = None, views: int = 3, lights: int = 3, texture: str = "checker",
            rig=None) -> "Path":
    """A job on ``rig`` (default configs/sim-rig.toml: drivers and emulators) written into ``d``:
    ``scene`` (default :data:`SIM_SCENE` with ``texture``), ``schedule`` (default ``views`` x
    ``lights`` steps, 1 + n on two rings each, two exposures), ``timing`` and ``executor`` (a table,
    or the TOML lines of one; default: no retries, 1 MB reserve, time scale 200). The ordering's
    budget is :data:`SIM_PLAN_BUDGET_S` unless ``executor`` names one. Returns the job file."""
    rig = rig or ROOT / "configs" / "sim-rig.toml"
    scene = scene if scene is not None else merged(SIM_SCENE, sample={"material": {"diffuse": {"kind": texture}}})
    schedule = schedule or schedule_doc(f"small-{views}x{lights}", rings([0.0, 45.0], [1, views - 1]),
                                        rings([15.0, 60.0], [1, lights - 1], 45.0))
    executor = {"retries": 0, "min_free_mb": 1, "time_scale": 200.0} if executor is None else executor
    if isinstance(executor, dict):
        executor = {"plan_budget_s": SIM_PLAN_BUDGET_S, **executor}
    elif "plan_budget_s" not in executor:
        executor = f"plan_budget_s = {SIM_PLAN_BUDGET_S}\n{executor}"
    (d / "scene.toml").write_text(toml_text(scene))
    (d / "schedule.toml").write_text(toml_text(schedule))
    job = d / "job.toml"
    text = toml_text({"rig": str(rig), "schedule": "schedule.toml", "scene": "scene.toml", "timing": timing or {},
                      **({"executor": executor} if isinstance(executor, dict) else {})})
    job.write_text(text + (f"[executor]\n{executor}" if isinstance(executor, str) else ""))
    return job


def oracle_scan(out, schedule, scene, *, rig=None, plan=None, **spec):
    """A new scan folder of ``scene`` rectified with the simulator's truth (an oracle scan): on the
    in-process simulated rig, or on ``rig`` in ``plan``'s order; ``spec``: further
    :class:`~btfrig.scanning.create.ScanSpec` fields."""
    from btfrig.calibrating.source import CalibrationSource
    from btfrig.scanning import ScanSpec, create_scan

    s = ScanSpec(schedule=schedule, scene=scene, rig=rig, **spec).with_calibration(CalibrationSource.oracle(scene))
    return create_scan(out, s, plan)


@pytest.fixture
def emulators(monkeypatch):
    """The device emulators a scan starts, collected as it starts them (a test looks at the
    devices' state while the scan pauses, or at the moves they recorded)."""
    from contextlib import contextmanager

    import btfrig.sim.emulators as emu_mod

    seen = []
    real = emu_mod.start_emulators

    @contextmanager
    def spy(*a, **k):
        with real(*a, **k) as emu:
            seen.append(emu)
            yield emu

    monkeypatch.setattr(emu_mod, "start_emulators", spy)
    return seen


class RecordingRig:
    """The session half of a fake rig: connect, home, make safe and close recorded in
    ``events`` in the order the engine calls them."""

    def __init__(self):
        self.events: list[str] = []

    def connect(self):
        self.events.append("connect")

    def home(self):
        self.events.append("home")

    def close(self):
        self.events.append("close")

    def make_safe(self):
        self.events.append("safe")


@pytest.fixture(scope="session")
def finished_scan(tmp_path_factory):
    """A captured, rectified and fitted (PCA RF, k = 2) scan on the in-process simulated rig,
    2 x 2 directions at 8 texels, built once per session; tests that change it take a copy
    (:func:`scan_copy`)."""
    from btfrig import processing, scanning

    scene = Scene.model_validate({
        "name": "finished", "seed": 3, "effects": ["sensor_noise"],
        "sample": {"size_mm": [40.0, 40.0], "material": {"diffuse": {"kind": "checker", "scale_mm": 8.0}}},
        "camera": {"resolution": [200, 200], "focal_px": 1200.0, "distance_mm": 600.0}})
    sch = Schedule.model_validate({
        "name": "finished-2x2", "views": {"kind": "rings", "theta_deg": [0.0, 40.0], "n_phi": [1, 1]},
        "lights": {"kind": "rings", "theta_deg": [10.0, 45.0], "n_phi": [1, 1]},
        "exposure": {"bracket_s": [0.02, 0.08]}, "output": {"resolution_px": 8, "dtype": "float32"}})
    folder = oracle_scan(tmp_path_factory.mktemp("finished") / "scan", sch, scene)
    scanning.scan(folder, progress=False)
    processing.rectify(folder, progress=False)
    processing.fit_pca_rf(folder, 2)
    return folder


@pytest.fixture
def scan_copy(finished_scan, tmp_path):
    """A private copy of :func:`finished_scan` (links copied as links)."""
    import shutil

    dst = tmp_path / "scan"
    shutil.copytree(finished_scan.root, dst, symlinks=True)
    return type(finished_scan)(dst)
