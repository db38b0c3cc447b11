"""Planar mirrors in the chain: the virtual viewpoints of a camera seen through them (a
kaleidoscope, rig.chain.mirror_viewpoints, Directions sampling "mirrors")."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from btfrig.rig.chain import Directions, Mirror, mirror_viewpoints

ROOT = Path(__file__).resolve().parents[2]


def test_one_mirror_reflects_the_camera_across_its_plane():
    # a vertical mirror at x = 50 facing -x: the camera at (0, 0, 600) appears at (100, 0, 600)
    m = Mirror(point_mm=(50.0, 0.0, 0.0), normal=(-2.0, 0.0, 0.0))
    vp = mirror_viewpoints((0.0, 0.0, 600.0), [m], 1, 90.0)
    assert [s for _, s in vp] == [(), (0,)]
    assert np.allclose(vp[1][0], [100.0, 0.0, 600.0])
    # a second bounce in the same mirror is the identity: not a new viewpoint
    assert len(mirror_viewpoints((0.0, 0.0, 600.0), [m], 3, 90.0)) == 2


def test_two_parallel_mirrors_give_the_images_of_a_corridor():
    # mirrors at x = +-50: images at x = +-100, +-200 (two bounces), +-300 (three)
    ms = [Mirror(point_mm=(50.0, 0.0, 0.0), normal=(-1.0, 0.0, 0.0)),
          Mirror(point_mm=(-50.0, 0.0, 0.0), normal=(1.0, 0.0, 0.0))]
    xs = sorted(round(float(p[0])) for p, _ in mirror_viewpoints((0.0, 0.0, 600.0), ms, 3, 90.0))
    assert xs == [-300, -200, -100, 0, 100, 200, 300]
    # an elevation cut: theta of (x, 0, 600) is atan(|x| / 600); up to 20 deg keeps |x| <= 218
    kept = mirror_viewpoints((0.0, 0.0, 600.0), ms, 3, 20.0)
    assert sorted(round(float(p[0])) for p, _ in kept) == [-200, -100, 0, 100, 200]
    assert all(math.degrees(math.atan2(abs(p[0]), p[2])) <= 20.0 for p, _ in kept)


def test_newyork03_kaleidoscope_has_22_views_up_to_76_deg():
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.dome import DomeKinematics

    kin = DomeKinematics(load_rig_config(ROOT / "configs" / "seed" / "newyork03-rig.toml"))
    # 1 + 3 + 6 + 12 sequences of up to three of the tube's three mirrors, no mirror twice in a row
    assert len(kin.cameras) == len(kin.flashes) == 22
    th = sorted(d.theta_deg for d in kin.cameras)
    assert th[0] == 0.0 and abs(th[-1] - 76.0) < 0.1          # [FH09] Table 2: 76 deg
    # three-fold symmetry: each elevation comes in multiples of 3, one controller arc per ring
    counts = {t: th.count(t) for t in set(th)}
    assert sorted(counts.values()) == [1, 3, 6, 6, 6]
    assert len({led.arc for led in kin.leds}) == 5
    # the projector shares the camera's path: the lights are the views
    assert {(d.theta_deg, d.phi_deg) for d in kin.cameras} == {(d.theta_deg, d.phi_deg) for d in kin.flashes}


def test_mirror_sampling_errors_name_the_field():
    with pytest.raises(ValidationError, match="needs camera_mm"):
        Directions(sampling="mirrors")
    with pytest.raises(ValidationError, match="only for sampling = 'mirrors'"):
        Directions(sampling="rings", theta_deg=[10.0], n_phi=[4], camera_mm=(0.0, 0.0, 1.0))
    with pytest.raises(ValidationError, match="not a direction"):
        Mirror(point_mm=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 0.0))
    # a camera below the sample plane sees nothing above it
    with pytest.raises(ValidationError, match="gives no direction"):
        Directions(sampling="mirrors", camera_mm=(0.0, 0.0, -600.0), max_bounces=0,
                   mirrors=[Mirror(point_mm=(0.0, 0.0, 0.0), normal=(1.0, 0.0, 0.0))])
