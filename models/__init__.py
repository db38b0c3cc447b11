"""BTF compression and modelling backends (seed sections 4-5), direction interpolation, tiling,
metrics and parameter sizes (sections 6-7). Imports numpy and scipy only; no rig, no zarr.

See :mod:`models.registry` for the list of methods and the common API."""
