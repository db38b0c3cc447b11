"""btfrig: control, acquisition and processing for a BTF measurement rig.

``import btfrig`` gives the library facade (:mod:`btfrig.api`): ``load_rig``, ``load_schedule``,
``load_scene``, ``load_job``, ``plan``, ``create_scan``, ``run``, ``rectify``, ``open_btf``, ``fit``
and ``config_path``. They are imported on first use, so importing a subpackage (``btfrig.rig``,
``btfrig.models``) loads nothing else.
"""

import importlib as _importlib
import os as _os
import signal as _signal
import sys as _sys
import types as _types


def _interrupted_at_startup(signum, frame):
    # nothing has been opened or written yet: say so and end at once (exit 130)
    _os.write(2, b"btfrig: interrupted during start-up; nothing was changed\n")
    _os._exit(130)


# Run as the program (`btfrig ...`, `python -m btfrig.cli`): a signal that arrives while the
# modules are still being imported ends the process with 130 and a message, not a traceback;
# btfrig.cli.main then installs the handlers that make the rig safe before exiting.
if _sys.argv[:1] == ["-m"] or _os.path.basename(_sys.argv[0] if _sys.argv else "") == "btfrig":
    _signal.signal(_signal.SIGINT, _interrupted_at_startup)
    _signal.signal(_signal.SIGTERM, _interrupted_at_startup)

from pathlib import Path as _Path  # noqa: E402

__version__ = "0.1.0"

# One installed namespace. The subpackages rig, acquisition, calibration, rectify, models and sim
# are the repository's top-level folders; an installed wheel holds them inside btfrig/
# (pyproject.toml maps them there), a source checkout keeps them beside this folder.
_here = _Path(__file__).resolve().parent
if not (_here / "rig").is_dir() and (_here.parent / "rig" / "__init__.py").is_file():
    __path__.append(str(_here.parent))

_API = ("config_path", "load_rig", "load_schedule", "load_scene", "load_job", "plan", "create_scan", "run",
        "rectify", "open_btf", "fit")
__all__ = ["__version__", *_API]


class _RectifyPackage(_types.ModuleType):
    """``btfrig.rectify`` is both the subpackage (``btfrig.rectify.scan``, ...) and the facade's
    :func:`btfrig.api.rectify`: calling the package calls the function."""

    def __call__(self, scan, *, camera=None, progress: bool = False):
        from btfrig.api import rectify

        return rectify(scan, camera=camera, progress=progress)


class _Package(_types.ModuleType):
    def __setattr__(self, name, value):
        # the import system binds a subpackage to its parent with setattr: make btfrig.rectify callable
        if name == "rectify" and isinstance(value, _types.ModuleType) and not isinstance(value, _RectifyPackage):
            value.__class__ = _RectifyPackage
        super().__setattr__(name, value)


def __getattr__(name: str):
    if name == "rectify":
        return _importlib.import_module("btfrig.rectify")
    if name in _API:
        from btfrig import api

        return getattr(api, name)
    raise AttributeError(f"module 'btfrig' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_API))


_sys.modules[__name__].__class__ = _Package
