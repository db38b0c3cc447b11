"""Measurement schedules: which view and light directions a scan visits, and with what exposures.

A schedule file (TOML) names a direction set for the views and one for the lights, the exposure
bracket and the rectified output size. Direction sets:

``rings``    explicit elevations ``theta_deg`` with ``n_phi`` equally spaced azimuths each
             (azimuth offset ``phi0_deg``), e.g. the Bonn/UTIA 81-direction hemisphere is
             theta 0, 15, 30, 45, 60, 75 deg with 1, 6, 12, 18, 20, 24 azimuths ([FH09] section 2).
             ``phi_offsets_deg`` adds one offset per ring (on top of ``phi0_deg``).
``bonn81``   that hemisphere.
``bonn151``  the Bonn Dome 1 sampling of the UBO2014 data: theta 0, 11, 23.5, 30, 37.5, 45, 52.5,
             60, 67.5, 75 deg with 1, 6, 12, 12, 12, 18, 18, 24, 24, 24 azimuths, rings offset by
             0, 15, 0, 15, 0, 0, 7.5, 0, 7.5, 0 deg (:func:`btfrig.core.directions.bonn_dome1`).
``uniform``  ``n`` directions spread uniformly over the hemisphere up to ``max_theta_deg``
             (a Fibonacci lattice: equal solid angle per direction).
``list``     explicit ``directions = [[theta, phi], ...]``.
``file``     a CSV file of ``theta,phi`` rows (degrees; a header row and ``#`` comments allowed),
             ``path`` relative to the schedule file; resolved into a ``list`` when loaded.

Steps are the full view x light product unless the schedule lists sparse ``pairs`` of
(view index, light index). ``[specular]`` densifies the lights near each view's mirror direction
([FH09] section 2: non-uniform sampling so a narrow specular peak is not missed): for every view it
adds the mirror direction and ``n`` lights on a ring of ``cone_deg`` around it, measured with that
view only.

``[adaptive]`` makes the view x light product a *domain* to sample, not a list of steps: the scan
spends ``images`` images in passes. The first pass (the schedule's :meth:`Schedule.steps`) is the
regular subset: every view with the same ``first_pass x images / n_views`` lights spread evenly
over the light table (:func:`regular_light_subset`). After each pass a per-view model is fitted,
the error of the reconstructed BTF is estimated at every unmeasured pair of the domain
(:mod:`btfrig.models.sampling`) and the next pass measures where it is largest, planned afresh;
``passes`` further passes share the rest of the budget. The driver is :mod:`btfrig.scanning.adaptive`.

``[scale]`` adds a dimension the schedule sets itself: a joint of the rig (its ``joint``) at each of
``settings`` (in the joint's units: mm for a prismatic joint, degrees for a revolute one; default
the joint's own ``settings``). KTH-TIPS ([FH09] sec. 2, Table 1) images every view x light at 9
scales, its camera at 9 distances from the sample. Every (view, light) step is taken at every
setting: the steps are the scales in order, each the view x light steps above, and each step
carries its scale's index and setting (:class:`Step`); the planner moves the joint there like any
other (a manual joint is the operator's prompt), the scan folder records it per image and
rectification writes one BTF per scale (docs/formats.md). Which joint, and whether the settings
are within its range, is checked against the rig (:func:`btfrig.acquisition.rig_schedule.resolve_scale`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from btfrig.core.config import Azimuth, Name, PathText, StrictModel, load_config
from btfrig.core.directions import Direction, bonn_dome1, direction_table, ring_directions, spread_subset
from btfrig.core.limits import MAX_BRACKET, MAX_DIRECTIONS, MAX_STEPS

#: A direction's elevation in a schedule (degrees): the hemisphere up to its horizon (90 degrees:
#: a light or a view edge-on; whether the rig reaches it is the rig's ``max_*_theta_deg``).
ScheduleTheta = Annotated[float, Field(ge=0.0, le=90.0)]

BONN81_THETA = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
BONN81_NPHI = (1, 6, 12, 18, 20, 24)


class DirectionSet(StrictModel):
    kind: Literal["rings", "bonn81", "bonn151", "uniform", "list", "file", "rig"]
    path: PathText | None = None
    theta_deg: list[ScheduleTheta] | None = Field(None, max_length=1000)
    n_phi: list[Annotated[int, Field(ge=1, le=MAX_DIRECTIONS)]] | None = Field(None, max_length=1000)
    phi0_deg: Azimuth = 0.0
    phi_offsets_deg: list[Azimuth] | None = Field(None, max_length=1000)
    n: int | None = Field(None, ge=1, le=MAX_DIRECTIONS)
    max_theta_deg: float = Field(75.0, gt=0, le=90.0)
    directions: list[tuple[ScheduleTheta, Azimuth]] | None = Field(None, max_length=MAX_DIRECTIONS)

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "rings":
            if not self.theta_deg or not self.n_phi:
                raise ValueError("kind 'rings' needs theta_deg and n_phi")
            if len(self.theta_deg) != len(self.n_phi):
                raise ValueError(f"theta_deg has {len(self.theta_deg)} entries but n_phi has {len(self.n_phi)}")
            if any(n < 1 for n in self.n_phi):
                raise ValueError("every n_phi must be at least 1")
            if any(not (0.0 <= t <= 90.0) for t in self.theta_deg):
                raise ValueError("theta_deg must lie in [0, 90] degrees")
            if self.phi_offsets_deg is not None and len(self.phi_offsets_deg) != len(self.theta_deg):
                raise ValueError(f"phi_offsets_deg has {len(self.phi_offsets_deg)} entries but theta_deg has "
                                 f"{len(self.theta_deg)} (one offset per ring)")
        elif self.phi_offsets_deg is not None:
            raise ValueError("phi_offsets_deg is only for kind 'rings'")
        if self.kind == "uniform" and self.n is None:
            raise ValueError("kind 'uniform' needs n")
        if self.kind == "file" and not self.path:
            raise ValueError("kind 'file' needs path = \"directions.csv\"")
        if self.kind == "list":
            if not self.directions:
                raise ValueError("kind 'list' needs directions = [[theta, phi], ...]")
            if any(not (0.0 <= t <= 90.0) for t, _ in self.directions):
                raise ValueError("every direction's theta must lie in [0, 90] degrees")
        if self.count() > MAX_DIRECTIONS:
            raise ValueError(f"{self.count()} directions; at most {MAX_DIRECTIONS} per table")
        return self

    def count(self) -> int:
        """How many directions the set resolves to (without resolving it; 0 for an unread file)."""
        if self.kind == "bonn81":
            return sum(BONN81_NPHI)
        if self.kind == "bonn151":
            return len(bonn_dome1())
        if self.kind == "rings":
            return sum(1 if t == 0.0 else n for t, n in zip(self.theta_deg or [], self.n_phi or []))
        if self.kind == "uniform":
            return self.n or 0
        if self.kind == "list":
            return len(self.directions or [])
        return 0

    def resolve(self) -> list[Direction]:
        if self.kind == "bonn81":
            return ring_directions(BONN81_THETA, BONN81_NPHI, 0.0)
        if self.kind == "bonn151":
            return bonn_dome1()
        if self.kind == "rings":
            offsets = [self.phi0_deg + o for o in (self.phi_offsets_deg or [0.0] * len(self.theta_deg))]
            return ring_directions(self.theta_deg, self.n_phi, offsets)
        if self.kind == "uniform":
            return uniform_hemisphere(self.n, self.max_theta_deg)
        if self.kind == "file":
            raise ValueError(f"direction file {self.path!r} was not resolved (load the schedule with load_schedule)")
        if self.kind == "rig":
            raise ValueError("lights kind 'rig' is the rig's own light sources: resolved with the rig "
                             "(acquisition.rig_schedule.expand_rig_lights; a job does it on load)")
        return [Direction(float(t), float(p) % 360.0) for t, p in self.directions]


class ExposureSpec(StrictModel):
    """The exposure bracket of every step.

    ``mode = "fixed"``: the times in ``bracket_s`` (strictly increasing).
    ``mode = "auto"``: metered per step (see :class:`acquisition.hdr.AutoBracket`): starting at
    ``meter_s``, shorter by ``ratio`` until no pixel saturates, then longer by ``ratio`` until the
    darkest pixels reach ``floor`` of full scale, within [``min_s``, ``max_s``] and at most
    ``max_frames`` frames. The metering frames are part of the bracket.
    """

    mode: Literal["fixed", "auto"] = "fixed"
    bracket_s: list[Annotated[float, Field(gt=0, le=3600)]] | None = Field(None, min_length=1, max_length=MAX_BRACKET)
    meter_s: float = Field(0.04, gt=0, le=3600)
    ratio: float = Field(4.0, gt=1.0, le=64.0)
    min_s: float = Field(1e-4, ge=1e-6, le=3600)
    max_s: float = Field(2.0, gt=0, le=3600)
    max_frames: int = Field(6, ge=1, le=MAX_BRACKET)
    floor: float = Field(0.02, gt=0, lt=1)
    dark_percentile: float = Field(1.0, ge=0, le=50)

    @model_validator(mode="after")
    def _check(self):
        if self.mode == "fixed":
            if not self.bracket_s:
                raise ValueError("mode 'fixed' needs bracket_s = [t1, t2, ...] in seconds")
            if any(not (t > 0) for t in self.bracket_s):
                raise ValueError("exposure times must be positive seconds")
            if sorted(self.bracket_s) != list(self.bracket_s) or len(set(self.bracket_s)) != len(self.bracket_s):
                raise ValueError("bracket_s must be strictly increasing")
        elif not (self.min_s <= self.meter_s <= self.max_s):
            raise ValueError(f"meter_s {self.meter_s} must lie in [min_s {self.min_s}, max_s {self.max_s}]")
        return self

    def bracket(self):
        """What the executor takes: a fixed list of times, or an :class:`AutoBracket`."""
        if self.mode == "fixed":
            return list(self.bracket_s)
        from btfrig.acquisition.hdr import AutoBracket

        return AutoBracket(self.meter_s, self.ratio, self.min_s, self.max_s, self.max_frames, self.floor,
                           self.dark_percentile)

    def planning_bracket(self) -> list[float]:
        """Times the planner assumes per step (auto: the metering exposure and one either side)."""
        if self.mode == "fixed":
            return list(self.bracket_s)
        return [max(self.meter_s / self.ratio, self.min_s), self.meter_s, min(self.meter_s * self.ratio, self.max_s)]


class OutputSpec(StrictModel):
    resolution_px: int = Field(64, ge=4, le=4096)
    dtype: Literal["float16", "float32"] = "float16"


class SpecularDensify(StrictModel):
    n: int = Field(6, ge=0, le=64)
    cone_deg: float = Field(10.0, gt=0, le=45)
    max_theta_deg: float = Field(85.0, gt=0, le=89)


class AdaptiveSpec(StrictModel):
    """An adaptive scan over the schedule's view x light domain (see the module docstring)."""

    images: int = Field(ge=2, le=MAX_STEPS, description="images of the whole scan (the budget, all passes)")
    first_pass: float = Field(0.5, gt=0.0, le=1.0,
                              description="fraction of images in the regular first pass (every view, the same lights)")
    passes: int = Field(8, ge=0, le=64, description="further passes after the first; they share the rest equally")
    model: Literal["pca-rf", "ptm-rf", "basis-interp"] = Field(
        "pca-rf", description="the model whose held-out error is estimated between passes (basis-interp: its lobes "
                              "chosen from the images so far; pca-rf's estimate where none passes)")
    k: int = Field(8, ge=1, le=1000, description="components of that model (PCA RF)")
    estimate: Literal["held-out", "bootstrap"] = Field(
        "held-out", description="error estimate: held-out residuals and neighbour spread, or a bootstrap")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of the bootstrap subsets")


StepIndex = Annotated[int, Field(ge=0, lt=MAX_DIRECTIONS)]

#: Settings of one ``[scale]`` dimension.
MAX_SCALES = 1000


class ScaleSpec(StrictModel):
    """A joint the schedule sets at each of its settings (a scale axis: KTH-TIPS' camera distance)."""

    joint: Name = Field(description="the rig joint the schedule sets (it must exist in the rig's chain)")
    settings: list[Annotated[float, Field(ge=-10_000.0, le=10_000.0)]] | None = Field(
        None, min_length=1, max_length=MAX_SCALES,
        description="its settings in the joint's units (mm, degrees), in scan order; default the joint's own "
                    "settings (each within the joint's range, one of its settings when it has them)")

    @model_validator(mode="after")
    def _distinct(self):
        if self.settings is not None and len(set(self.settings)) != len(self.settings):
            raise ValueError(f"scale.settings lists a setting twice: {self.settings}")
        return self

    def values(self) -> list[float]:
        if self.settings is None:
            raise ValueError(f"scale.settings of joint {self.joint!r} was not resolved (the joint's own settings "
                             "are taken from the rig: acquisition.rig_schedule.resolve_scale; a job does it on load)")
        return [float(v) for v in self.settings]


class Schedule(StrictModel):
    name: Name
    views: DirectionSet
    lights: DirectionSet
    exposure: ExposureSpec
    output: OutputSpec = OutputSpec()
    pairs: list[tuple[StepIndex, StepIndex]] | None = Field(None, max_length=MAX_STEPS)
    specular: SpecularDensify | None = None
    adaptive: AdaptiveSpec | None = None
    scale: ScaleSpec | None = None

    @model_validator(mode="after")
    def _scale(self):
        if self.scale is not None and self.adaptive is not None:
            raise ValueError("[scale] with [adaptive]: an adaptive scan samples one view x light domain; "
                             "give one of them")
        return self

    @property
    def n_scales(self) -> int:
        """Settings of the ``[scale]`` dimension (1 without one; 0 when they are the rig's, not yet read)."""
        if self.scale is None:
            return 1
        return len(self.scale.settings) if self.scale.settings is not None else 0

    @model_validator(mode="after")
    def _rig_lights(self):
        if self.views.kind == "rig":
            raise ValueError("views: kind 'rig' is for the lights (the rig's own light sources at each view)")
        if self.lights.kind == "rig" and (self.pairs is not None or self.specular is not None
                                          or self.adaptive is not None):
            raise ValueError("lights kind 'rig' makes the (view, light) pairs from the rig: give no pairs, "
                             "[specular] or [adaptive]")
        return self

    @model_validator(mode="after")
    def _adaptive(self):
        if self.adaptive is not None:
            if self.pairs is not None or self.specular is not None:
                raise ValueError("[adaptive] samples the view x light domain: give no pairs and no [specular]")
            nv, nl = self.views.count(), self.lights.count()
            if self.adaptive.images > nv * nl:
                raise ValueError(f"adaptive.images {self.adaptive.images} exceeds the {nv} views x {nl} lights domain")
            if self.adaptive.images < nv:
                raise ValueError(f"adaptive.images {self.adaptive.images} is fewer than the {nv} views "
                                 "(the first pass measures every view)")
        return self

    @model_validator(mode="after")
    def _steps(self):
        nv, nl = self.views.count(), self.lights.count()
        if self.specular is not None:
            nl += nv * (self.specular.n + 1)
        n = len(self.pairs) if self.pairs is not None else nv * nl
        if n > MAX_STEPS:
            raise ValueError(f"{nv} views x {nl} lights = {n} steps; at most {MAX_STEPS} per scan")
        if n * max(self.n_scales, 1) > MAX_STEPS:
            raise ValueError(f"{n} (view, light) steps x {self.n_scales} scales = {n * self.n_scales} steps; "
                             f"at most {MAX_STEPS} per scan")
        return self

    @model_validator(mode="after")
    def _pairs(self):
        if self.pairs is not None and self.specular is not None:
            raise ValueError("give either pairs or [specular], not both")
        if self.pairs is not None:
            if not self.pairs:
                raise ValueError("pairs is empty")
            if self.views.kind == "file" or self.lights.kind == "file":
                return self          # checked again once the files are read
            nv, nl = len(self.views.resolve()), len(self.lights.resolve())
            bad = [p for p in self.pairs if not (0 <= p[0] < nv and 0 <= p[1] < nl)]
            if bad:
                raise ValueError(f"pairs {bad[:3]} index outside the {nv} views x {nl} lights")
            if len(set(self.pairs)) != len(self.pairs):
                raise ValueError("pairs lists a (view, light) pair twice")
        return self

    def tables(self) -> tuple[list[Direction], list[Direction]]:
        """(view directions, light directions), the lights including any specular densification."""
        views = self.views.resolve()
        lights = self.lights.resolve()
        if self.specular is not None:
            lights = lights + [d for d in self._specular_extra(views)[1] if d not in lights]
        return views, lights

    def _specular_extra(self, views: list[Direction]) -> tuple[list[tuple[int, Direction]], list[Direction]]:
        sp = self.specular
        per_view, table = [], []
        for vi, v in enumerate(views):
            m = Direction(v.theta_deg, (v.phi_deg + 180.0) % 360.0)
            cands = [m] + cone_ring(m, sp.cone_deg, sp.n)
            for d in cands:
                d = Direction(round(d.theta_deg, 9), round(d.phi_deg, 9) % 360.0)
                if d.theta_deg <= sp.max_theta_deg:
                    per_view.append((vi, d))
                    if d not in table:
                        table.append(d)
        return per_view, table

    def first_pass_pairs(self) -> list[tuple[int, int]]:
        """An adaptive schedule's first pass: every view with the regular light subset."""
        a = self.adaptive
        views, lights = self.tables()
        per_view = max(1, min(len(lights), int(round(a.first_pass * a.images / len(views)))))
        subset = regular_light_subset(lights, per_view)
        return sorted((v, int(l)) for v in range(len(views)) for l in subset)

    def steps(self) -> list[Step]:
        """The steps in schedule order (view-major), numbered 0..n-1 (an adaptive schedule: its
        first pass). With a ``[scale]``: the view x light steps at each scale setting in turn
        (scale-major), each step carrying its scale."""
        base = self._base_steps()
        if self.scale is None:
            return base
        joint, out = self.scale.joint, []
        for k, v in enumerate(self.scale.values()):
            out += [Step(len(out) + i, s.view_index, s.light_index, s.view, s.light, k, joint, v)
                    for i, s in enumerate(base)]
        return out

    def _base_steps(self) -> list[Step]:
        views, lights = self.tables()
        if self.adaptive is not None:
            pairs = self.first_pass_pairs()
        elif self.pairs is not None:
            pairs = sorted(self.pairs)
        elif self.specular is not None:
            n_base = len(self.lights.resolve())
            index = {d: i for i, d in enumerate(lights)}
            pairs = {(vi, li) for vi in range(len(views)) for li in range(n_base)}
            pairs |= {(vi, index[d]) for vi, d in self._specular_extra(views)[0]}
            pairs = sorted(pairs)
        else:
            return full_product(views, lights)
        return [Step(k, vi, li, views[vi], lights[li]) for k, (vi, li) in enumerate(pairs)]


def regular_light_subset(lights: list[Direction], n: int) -> list[int]:
    """Indices (sorted) of ``n`` lights of a table spread as evenly as it allows (farthest-point
    sampling from the light nearest the pole, :func:`btfrig.core.directions.spread_subset`): the
    regular subset an adaptive first pass measures, and what it is compared with."""
    return sorted(int(i) for i in spread_subset(direction_table(lights), n))


def cone_ring(center: Direction, radius_deg: float, n: int) -> list[Direction]:
    """``n`` directions at angular distance ``radius_deg`` around ``center``, evenly spaced."""
    c = center.unit()
    a = np.cross(c, [0.0, 0.0, 1.0]) if abs(c[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(c, a)
    r = np.radians(radius_deg)
    out = []
    for k in range(n):
        w = 2 * np.pi * k / n
        v = np.cos(r) * c + np.sin(r) * (np.cos(w) * a + np.sin(w) * b)
        out.append(Direction.from_unit(v))
    return out


@dataclass(frozen=True)
class Step:
    """One capture step: a view and a light, by their indices in the schedule's tables; with a
    ``[scale]`` also its scale's index and the setting of the scale joint."""

    index: int
    view_index: int
    light_index: int
    view: Direction
    light: Direction
    scale_index: int | None = None
    scale_joint: str | None = None
    scale_value: float | None = None

    @property
    def axes(self) -> dict[str, float]:
        """The joints the schedule sets at this step (the scale joint's setting; empty without one)."""
        return {} if self.scale_joint is None else {self.scale_joint: float(self.scale_value)}


def uniform_hemisphere(n: int, max_theta_deg: float = 90.0) -> list[Direction]:
    """Fibonacci lattice on the spherical cap theta <= max_theta: equal-area cells."""
    zmin = np.cos(np.radians(max_theta_deg))
    k = np.arange(n) + 0.5
    z = 1.0 - k / n * (1.0 - zmin)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    phi = np.degrees(k * golden) % 360.0
    theta = np.degrees(np.arccos(z))
    return [Direction(float(t), float(p)) for t, p in zip(theta, phi)]


def full_product(views: list[Direction], lights: list[Direction]) -> list[Step]:
    """Every (view, light) pair, view-major (the order a plain script would take)."""
    steps = []
    for vi, v in enumerate(views):
        for li, l in enumerate(lights):
            steps.append(Step(len(steps), vi, li, v, l))
    return steps


def read_direction_csv(path: Path) -> list[tuple[float, float]]:
    """``theta,phi`` rows (degrees) of a direction file; at most MAX_DIRECTIONS rows."""
    from btfrig.core.io import read_file_bounded
    from btfrig.core.limits import MAX_DOCUMENT_BYTES

    data = read_file_bounded(Path(path), MAX_DOCUMENT_BYTES)    # (a FileFormatError is a ValueError)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    out = []
    for no, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p.strip() for p in line.replace(";", ",").split(",")]
        try:
            t, ph = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            if no == 1:
                continue          # a header row
            raise ValueError(f"{path}:{no}: expected 'theta,phi' in degrees, got {line!r}") from None
        if not (math.isfinite(t) and math.isfinite(ph)):
            raise ValueError(f"{path}:{no}: direction {line!r} is not two finite angles in degrees")
        out.append((t, ph))
        if len(out) > MAX_DIRECTIONS:
            raise ValueError(f"{path}: more than {MAX_DIRECTIONS} directions")
    if not out:
        raise ValueError(f"{path}: no directions")
    return out


def load_schedule(path: Path | str) -> Schedule:
    """Load a schedule; direction files are read and inlined, so the result is self-contained."""
    import tomllib

    from btfrig.core.config import ConfigError, validate_config

    path = Path(path)
    sch = load_config(path, Schedule)
    if sch.views.kind != "file" and sch.lights.kind != "file":
        return sch
    from btfrig.core.io import read_file_bounded
    from btfrig.core.limits import MAX_DOCUMENT_BYTES

    data = tomllib.loads(read_file_bounded(path, MAX_DOCUMENT_BYTES).decode("utf-8"))   # (load_config read it)
    for key in ("views", "lights"):
        ds = getattr(sch, key)
        if ds.kind == "file":
            f = (path.parent / ds.path)
            try:
                dirs = read_direction_csv(f)
            except OSError as exc:
                raise ConfigError(path, [f"{key}.path: cannot read {f} ({exc.strerror or exc})"]) from None
            except ValueError as exc:
                raise ConfigError(path, [f"{key}.path: {exc}"]) from None
            data[key] = {"kind": "list", "directions": dirs}
    return validate_config(data, Schedule, path)
