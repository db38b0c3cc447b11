"""BTF compression and modelling backends ([FH09] sections 4-5), direction interpolation, tiling,
metrics and parameter sizes (sections 6-7). Imports numpy and scipy only; no rig, no zarr.

See :mod:`btfrig.models.registry` for the list of methods and the common API.

[FH09] J. Filip, M. Haindl, "Bidirectional Texture Function Modeling: A State of the Art Survey",
IEEE Transactions on Pattern Analysis and Machine Intelligence 31(11), 2009.
"""
