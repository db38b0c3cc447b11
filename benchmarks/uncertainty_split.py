"""Where a simulated scan's reflectance error comes from, and how well btf.zarr's ``btf_sd`` covers it.

For each image named on the command line (``VIEW,LIGHT``) of a rectified simulated scan, the scene
is rendered again at the image's true pose through the true camera with nothing of the measurement
in it (no noise, no vignetting, no saturation; full-colour pixels, the camera's 2 x 2 samples a
pixel), rectified with the true camera and put on the reflectance scale with the true light: the
*camera's own target*, what the measurement would give if nothing in it erred. The same image is
also passed through an RGGB mosaic and a bilinear demosaic (the scan's demosaic is LibRaw's
bilinear one). Printed per image, as RMS relative differences over the valid texels:

* ``demosaic``: the demosaiced target against the target (the colour mosaic's sampling);
* ``rest``: the measured cube against the demosaiced target (noise, calibration, registration);
* ``definition``: the target against the truth (``truth/btf_texel_dirs.zarr``: on a relief an
  orthographic, point-sampled texel mean, not what a camera sees);

and the share of texels within one and two of the stored standard deviations against the target
and against the truth. docs/formats.md quotes these for the demo job's woven fabric.

    uv run python benchmarks/uncertainty_split.py SCAN_DIR 0,0 0,7 5,6 ...
"""

from __future__ import annotations

import sys
from pathlib import Path


def split(scan_dir: Path, images: list[tuple[int, int]]) -> dict:
    from btfrig.formats.scan import ScanFolder
    from btfrig.processing.accuracy import camera_target_split

    return camera_target_split(ScanFolder(Path(scan_dir)), images)


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    images = [tuple(int(x) for x in a.split(",")) for a in argv[1:]]
    out = split(Path(argv[0]), images)
    for r in out["images"]:
        print(f"view {r['view']} light {r['light']}: demosaic {r['demosaic']:.4f}  rest {r['rest']:.4f}  "
              f"definition {r['definition']:.4f}  within 1 sd: of the target {r['within_target']:.3f}, "
              f"of the truth {r['within_truth']:.3f}")
    c = out["coverage"]
    print(f"all: within 1 (2) sd of the target {c['target']:.3f} ({c['target_2sd']:.3f}), "
          f"of the truth {c['truth']:.3f} ({c['truth_2sd']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
