"""btfrig: control, acquisition and processing for a BTF measurement rig."""

from pathlib import Path as _Path

__version__ = "0.1.0"

# One installed namespace. The subpackages rig, acquisition, calibration, rectify, models and sim
# are the repository's top-level folders; an installed wheel holds them inside btfrig/
# (pyproject.toml maps them there), a source checkout keeps them beside this folder.
_here = _Path(__file__).resolve().parent
if not (_here / "rig").is_dir() and (_here.parent / "rig" / "__init__.py").is_file():
    __path__.append(str(_here.parent))
