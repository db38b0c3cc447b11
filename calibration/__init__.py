#: The mrcal lens model a camera calibration solves unless told otherwise; here rather than in
#: intrinsics.py (which re-exports it) so the command line's parsers name it without importing the
#: solver's modules.
DEFAULT_LENSMODEL = "LENSMODEL_OPENCV8"
