"""Processing a scan folder after capture: rectification into ``btf.zarr``, the scan's model, the
report, its accuracy against the simulator's truth, and ``btfrig verify``.

=====================  ==================================================================
:mod:`.rectify`        HDR images -> ``btf.zarr`` through the scan's calibration (:func:`rectify`)
:mod:`.fit`            the scan's PCA RF model (:func:`fit_pca_rf`)
:mod:`.report`         figures and numbers (:func:`report`)
:mod:`.accuracy`       registration and MAE against the truth, image by image
:mod:`.verify`         is the folder intact, are its products made from it
=====================  ==================================================================

The names below are imported when first used (PEP 562): importing one submodule (``verify``,
for ``btfrig fit``'s source record) does not import rectification, OpenCV and the scan
machinery with it.
"""

import sys
import types
from importlib import import_module

_WHERE = {"fit_pca_rf": "fit", "led_distance": "rectify", "rectify": "rectify",
          "resample_directions": "rectify", "report": "report"}

__all__ = ["fit_pca_rf", "led_distance", "rectify", "report", "resample_directions"]


def __getattr__(name):
    if name in _WHERE:
        value = getattr(import_module(f"{__name__}.{_WHERE[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """The package, whose names ``rectify`` and ``report`` stay the functions when the submodules
    of the same names are imported (the import system sets a submodule as its package's
    attribute; they were the functions when this package imported them eagerly)."""

    def __setattr__(self, name, value):
        if name in _WHERE and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
