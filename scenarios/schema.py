"""The scenario schema: what a scenario TOML file may say, validated strictly (pydantic v2).

Every table rejects unknown keys and wrong types (`extra="forbid"`, `strict=True`; an int is
accepted where a float is expected, nothing else is coerced). Sections that configure an
existing component are generated from that component's dataclass (`GpsConfig`,
`LocalizerConfig`, `GtsamConfig`, the effect stages, ...): one set of defaults and one set of
range checks, the component's own, run at validation time so that a bad value is reported with
its field path like any other schema error. `scenarios.loader` reads the file, applies
`--set` overrides and turns validation errors into messages naming the file and the field.

Units are SI, as everywhere; the few angles a user types in degrees say so in their names.
Denial windows are (t_start, t_end) in scenario seconds; `inf` ends a window with the run.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Annotated, Any, Literal, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    create_model,
    field_validator,
    model_validator,
)

from orthonav import matcher as matcher_registry
from orthonav.logs.schemas import DEFAULT_START_UTC, utc_ns
from orthonav.matcher.localizer import LocalizerConfig
from orthonav.matcher.relocalize import RelocalizerConfig
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.errors import LogError, OrthonavError
from orthonav.nav.estimators.base import EstimatorConfig, GateConfig, GpsInit
from orthonav.nav.estimators.gtsam_estimator import GtsamConfig
from orthonav.nav.imu_model import IMU_PRESETS, ImuNoise
from orthonav.sim.aircraft import MOTOR_INPUTS, VEHICLES
from orthonav.sim.camera import CameraConfig
from orthonav.sim.effects import (
    Clouds,
    ColorShift,
    EffectsConfig,
    Haze,
    Jpeg,
    MotionBlur,
    Optics,
    Phenology,
    Photometric,
    Radiometry,
    Relief,
    SensorNoise,
    SunShadows,
    Transients,
    effects_preset,
    is_preset,
    preset_names,
)
from orthonav.sim.sensors import BaroConfig, GpsConfig, HeadingConfig
from orthonav.sim.wind import Wind

STRICT = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)
Pair = Annotated[list[float], Field(min_length=2, max_length=2)]
# A time window; its end may be `inf` (until the end of the run).
Window = Annotated[list[Annotated[float, Field(allow_inf_nan=True)]], Field(min_length=2, max_length=2)]
NonNeg = Annotated[float, Field(ge=0.0)]
Pos = Annotated[float, Field(gt=0.0)]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]


class Section(BaseModel):
    """Base of every table: strict, closed, immutable."""

    model_config = STRICT


# -- sections generated from component dataclasses ------------------------------------------------
_SIMPLE = {float, int, bool, str}


def _field_type(tp: Any, owner: type, name: str) -> Any:
    """The pydantic type of a dataclass field: scalars as is, `X | None` as optional, fixed
    tuples of floats as fixed-length lists (TOML has arrays, not tuples)."""
    if tp in _SIMPLE:
        return tp
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return _field_type(rest[0], owner, name) | None
    if origin is tuple and args and all(a is float for a in args):
        return Annotated[list[float], Field(min_length=len(args), max_length=len(args))]
    raise TypeError(f"{owner.__name__}.{name}: type {tp!r} has no scenario representation; exclude it")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return list(f.default) if isinstance(f.default, tuple) else f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return ...


def _fields_of(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, tuple[Any, Any]]:
    hints = typing.get_type_hints(cls)
    return {f.name: (_field_type(hints[f.name], cls, f.name), _default(f))
            for f in dataclasses.fields(cls) if f.name not in exclude and f.init}


def build_dataclass(cls: type, section: BaseModel, names: typing.Iterable[str] | None = None, **extra) -> Any:
    """Instantiate component dataclass `cls` from a section's fields (all those `cls` has, or
    `names`; lists back to tuples) and `extra`."""
    keys = set(f.name for f in dataclasses.fields(cls) if f.init) - set(extra)
    values = {k: getattr(section, k) for k in (names if names is not None else type(section).model_fields) if k in keys}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return cls(**values, **extra)


class ComponentSection(Section):
    """A section generated from component dataclasses (`_components`), which validates by
    building them: their range checks become schema errors."""

    _components: typing.ClassVar[tuple[tuple[type, tuple[str, ...]], ...]] = ()

    @model_validator(mode="after")
    def _build_components(self):
        for cls, _exclude in self._components:
            try:
                self.build(cls)
            except OrthonavError as exc:
                raise ValueError(_strip_prefix(str(exc), type(self).model_fields)) from None
        return self

    def build(self, cls: type, **extra) -> Any:
        """The component `cls` from this section (fields excluded from the section come from
        `extra` or the dataclass defaults)."""
        exclude = dict(self._components)[cls]
        return build_dataclass(cls, self, set(_fields_of(cls, exclude)), **extra)


def _strip_prefix(message: str, fields: dict) -> str:
    """'gps.rate_hz: expected ...' -> 'rate_hz: expected ...' (the loader prefixes the path)."""
    head, sep, rest = message.partition(": ")
    leaf = head.rsplit(".", 1)[-1]
    return f"{leaf}: {rest}" if sep and leaf in fields else message


def component_section(name: str, *parts: tuple[type, tuple[str, ...]], doc: str, base: type = ComponentSection,
                      **extra: tuple[Any, Any]) -> type[ComponentSection]:
    """A strict section with the fields of each (dataclass, excluded fields) in `parts`."""
    fields: dict[str, tuple[Any, Any]] = {}
    for cls, exclude in parts:
        fields.update(_fields_of(cls, exclude))
    fields.update(extra)
    model = create_model(name, __base__=base, __doc__=doc, **fields)
    model._components = tuple(parts)
    return model


# -- effects --------------------------------------------------------------------------------------
_EFFECT_STAGES = {"color": ColorShift, "photometric": Photometric, "clouds": Clouds, "haze": Haze,
                  "blur": MotionBlur, "noise": SensorNoise, "jpeg": Jpeg, "relief": Relief, "transients": Transients,
                  "phenology": Phenology, "shadows": SunShadows, "radiometry": Radiometry, "optics": Optics}
_STAGE_SECTIONS = {k: component_section(f"{cls.__name__}Section", (cls, ()), doc=f"sim.effects.{cls.__name__}.")
                   for k, cls in _EFFECT_STAGES.items()}


# Each stage's section under a name of its own, for the annotations of Effects (a string key
# such as _STAGE_SECTIONS["clouds"] in an annotation reads as a quoted type to ruff's UP037,
# whose fix unquotes it into a name).
(_ColorStage, _PhotometricStage, _CloudsStage, _HazeStage, _BlurStage, _NoiseStage, _JpegStage, _ReliefStage,
 _TransientsStage, _PhenologyStage, _ShadowsStage, _RadiometryStage, _OpticsStage) = (
    _STAGE_SECTIONS[k] for k in ("color", "photometric", "clouds", "haze", "blur", "noise", "jpeg", "relief", "transients",
                                 "phenology", "shadows", "radiometry", "optics"))


class Effects(Section):
    """Appearance effects (sim.effects): start from `preset` (default "off"; "epoch" or
    "epoch:S" is the calibrated cross-epoch change at strength S) and replace the stages given
    as tables, e.g. `effects = {preset = "mild", clouds = {coverage = 0.3}}`."""

    preset: str = "off"
    color: _ColorStage | None = None  # type: ignore[valid-type]
    photometric: _PhotometricStage | None = None  # type: ignore[valid-type]
    clouds: _CloudsStage | None = None  # type: ignore[valid-type]
    haze: _HazeStage | None = None  # type: ignore[valid-type]
    blur: _BlurStage | None = None  # type: ignore[valid-type]
    noise: _NoiseStage | None = None  # type: ignore[valid-type]
    jpeg: _JpegStage | None = None  # type: ignore[valid-type]
    relief: _ReliefStage | None = None  # type: ignore[valid-type]
    transients: _TransientsStage | None = None  # type: ignore[valid-type]
    phenology: _PhenologyStage | None = None  # type: ignore[valid-type]
    shadows: _ShadowsStage | None = None  # type: ignore[valid-type]
    radiometry: _RadiometryStage | None = None  # type: ignore[valid-type]
    optics: _OpticsStage | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _known_preset(self):
        if not is_preset(self.preset):
            raise ValueError(f"preset: unknown effects preset {self.preset!r}; expected one of {preset_names()}")
        return self

    def config(self) -> EffectsConfig:
        """The sim.effects.EffectsConfig: the preset with the given stages replaced."""
        stages = {k: getattr(self, k).build(cls) for k, cls in _EFFECT_STAGES.items() if getattr(self, k) is not None}
        return dataclasses.replace(effects_preset(self.preset), **stages)


def effects_config(value: str | Effects | None) -> EffectsConfig:
    """A preset name, an Effects table or None (off) as an EffectsConfig."""
    if value is None:
        return effects_preset("off")
    return effects_preset(value) if isinstance(value, str) else value.config()


def _effects_preset(name: str) -> str:
    if not is_preset(name):
        raise ValueError(f"unknown effects preset {name!r}; expected one of {preset_names()} or an effects table")
    return name


def _effects_kind(value: Any) -> str | None:
    return "str" if isinstance(value, str) else ("Effects" if isinstance(value, (dict, Effects)) else None)


# A preset name or a table; the tags are the branch names scenarios.loader strips from error paths.
EffectsValue = Annotated[
    Annotated[Annotated[str, AfterValidator(_effects_preset)], Tag("str")] | Annotated[Effects, Tag("Effects")],
    Discriminator(_effects_kind, custom_error_type="effects_value",
                  custom_error_message="expected an effects preset name or an effects table"),
]


# -- scenario sections ----------------------------------------------------------------------------
WindSection = component_section("WindSection", (Wind, ()), doc="sim.wind.Wind.")


class Vehicle(Section):
    """The aircraft (a JSBSim model from sim.aircraft.VEHICLES), optionally its kind as a check,
    its speed (default: the vehicle's cruise speed) and the wind."""

    aircraft: str = "J3Cub"
    kind: Literal["fixed_wing", "multirotor"] | None = None
    speed_mps: Pos | None = None
    wind: WindSection | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _known_aircraft(self):
        spec = VEHICLES.get(self.aircraft)
        if spec is None:
            raise ValueError(f"aircraft: unknown aircraft {self.aircraft!r}; expected one of {sorted(VEHICLES)}")
        if self.kind is not None and self.kind != spec.kind:
            raise ValueError(f"kind: {self.aircraft} is a {spec.kind}, not a {self.kind}")
        return self


class MapSection(Section):
    """`name`: a shipped map (`autzen`, `vienna`) or a georeferenced raster path (relative to
    the scenario file). `render`: optionally another raster of the same area for the camera to
    render from (a second epoch or source); the localizer always matches against `name`."""

    name: str
    render: str | None = None


class _Heights(Section):
    """Exactly one of a height above the ground or above the WGS84 ellipsoid (m)."""

    height_agl_m: Pos | list[Pos] | None = None
    height_ellipsoid_m: float | list[float] | None = None

    @model_validator(mode="after")
    def _one_height(self):
        if (self.height_agl_m is None) == (self.height_ellipsoid_m is None):
            raise ValueError("give exactly one of height_agl_m or height_ellipsoid_m")
        return self

    def heights(self) -> dict[str, Any]:
        return {"height_agl_m": self.height_agl_m, "height_ellipsoid_m": self.height_ellipsoid_m}


class RacetrackRoute(_Heights):
    """sim.routes.racetrack: a closed clockwise racetrack."""

    kind: Literal["racetrack"]
    center_ne: Pair = [0.0, 0.0]
    length_m: Pos
    turn_radius_m: Pos
    heading_deg: float = 0.0


class LawnmowerRoute(_Heights):
    """sim.routes.lawnmower: a closed survey pattern."""

    kind: Literal["lawnmower"]
    center_ne: Pair = [0.0, 0.0]
    width_m: Pos
    length_m: Pos
    spacing_m: Pos
    heading_deg: float = 0.0


class WaypointRoute(_Heights):
    """Waypoints in local north/east metres (`points_ne`) or WGS84 degrees (`latlon_deg`)."""

    kind: Literal["waypoints"]
    points_ne: list[Pair] | None = None
    latlon_deg: list[Pair] | None = None
    closed: bool = False

    @model_validator(mode="after")
    def _one_point_list(self):
        if (self.points_ne is None) == (self.latlon_deg is None):
            raise ValueError("give exactly one of points_ne or latlon_deg")
        return self


RouteSection = Annotated[RacetrackRoute | LawnmowerRoute | WaypointRoute, Field(discriminator="kind")]

DEFAULT_IMU = "consumer-mems"
ImuNoiseSection = component_section("ImuNoiseSection", (ImuNoise, ()), doc="nav.imu_model.ImuNoise (Kalibr units).")


class Imu(Section):
    """IMU noise: a preset of nav.imu_model.IMU_PRESETS, or explicit Kalibr parameters in
    `noise` (not both; neither: "consumer-mems"), and the rate."""

    preset: str | None = None
    noise: ImuNoiseSection | None = None  # type: ignore[valid-type]
    rate_hz: Pos = 200.0

    @model_validator(mode="after")
    def _preset_or_noise(self):
        if self.noise is not None and self.preset is not None:
            raise ValueError("give either preset or noise, not both")
        if self.noise is None and self.preset_name not in IMU_PRESETS:
            raise ValueError(f"preset: unknown IMU preset {self.preset!r}; expected one of {sorted(IMU_PRESETS)}")
        return self

    @property
    def preset_name(self) -> str:
        return self.preset if self.preset is not None else DEFAULT_IMU

    def imu_noise(self) -> ImuNoise:
        return self.noise.build(ImuNoise) if self.noise is not None else IMU_PRESETS[self.preset_name]


_ENABLED = (bool, True)
Gps = component_section("Gps", (GpsConfig, ("denial",)), doc="sim.sensors.GpsConfig (denial: see gps_denial).")
Baro = component_section("Baro", (BaroConfig, ()), doc="sim.sensors.BaroConfig; `enabled = false` leaves it out.",
                         enabled=_ENABLED)
Heading = component_section("Heading", (HeadingConfig, ()),
                            doc="sim.sensors.HeadingConfig; `enabled = false` leaves it out.", enabled=_ENABLED)


class Sensors(Section):
    imu: Imu = Imu()
    gps: Gps = Gps()  # type: ignore[valid-type]
    baro: Baro = Baro()  # type: ignore[valid-type]
    heading: Heading = Heading()  # type: ignore[valid-type]


class GpsDenial(Section):
    """Windows [t_start, t_end) without GPS, in time order, not overlapping; `inf` = to the end."""

    windows: list[Window] = []

    @model_validator(mode="after")
    def _ordered(self):
        prev_end = -math.inf
        for i, (t0, t1) in enumerate(self.windows):
            if not (math.isfinite(t0) and t0 >= 0 and t1 > t0):
                raise ValueError(f"windows[{i}]: expected [t_start >= 0, t_end > t_start], got {[t0, t1]}")
            if t0 < prev_end:
                raise ValueError(f"windows[{i}]: starts at {t0} s before the previous window ends ({prev_end} s)")
            prev_end = t1
        return self


Camera = component_section(
    "Camera", (PinholeCamera, ("r_cam_body", "lever_arm_body")), (CameraConfig, ("effects",)),
    doc="nav.camera.PinholeCamera (nadir mount) + sim.camera.CameraConfig; `effects` per frame.",
    effects=(EffectsValue | None, None),
)

Localizer = component_section("Localizer", (LocalizerConfig, ("latency_s",)),
                              doc="matcher.LocalizerConfig (latency: fix_source.latency_s).")


class MatcherSection(Section):
    """The matcher (`matcher.available()`), LiteSAM's own settings (mode "full"/"opt",
    precision "fp32"/"bf16", `weights`: a safetensors path relative to the scenario file,
    "random" for a seeded random init (plumbing only) or unset for the shipped weights;
    `input_size`: the long side the frame is shrunk to; the map crop is shrunk by the same
    factor, so both show the ground at one scale, and a crop grown by a wide prior costs its
    pixels rather than meeting the frame at another scale),
    extra `options` passed to `matcher.load`, and the
    localizer's settings."""

    name: str = "sift"
    mode: Literal["full", "opt"] | None = None
    weights: str | None = None
    precision: Literal["fp32", "bf16"] | None = None
    input_size: Annotated[int, Field(ge=64)] | None = None
    num_threads: Annotated[int, Field(ge=1)] | None = None
    options: dict[str, bool | int | float | str] = {}
    localizer: Localizer = Localizer()  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _known_matcher(self):
        names = [n for n in matcher_registry.available() if n != "litesam-opt"]
        if self.name not in names:
            raise ValueError(f"name: unknown matcher {self.name!r}; expected one of {names} "
                             "(LiteSAM's optimized variant is name = 'litesam', mode = 'opt')")
        if self.name != "litesam":
            for key in ("mode", "weights", "precision", "input_size"):
                if getattr(self, key) is not None:
                    raise ValueError(f"{key}: only applies to name = 'litesam' (this is {self.name!r})")
        return self

    @property
    def registry_name(self) -> str:
        return "litesam-opt" if self.name == "litesam" and self.mode == "opt" else self.name


class Oracle(Section):
    """Fixes from the truth (camera centre at capture) plus Gaussian noise of these sigmas,
    reported with covariance (scale · sigma)²: scale != 1 states a wrong covariance. Like a
    matcher's fix each carries the vehicle heading, the true one plus noise of `sigma_yaw_deg`
    (0: no heading)."""

    sigma_horizontal_m: NonNeg = 2.0
    sigma_vertical_m: NonNeg = 3.0
    reported_sigma_scale: Pos = 1.0
    sigma_yaw_deg: NonNeg = 0.5


class FixSource(Section):
    """Where absolute fixes come from: `matcher` (render, match, localize on the estimate) or
    `oracle` (perturbed truth, for isolating fusion). `latency_s`: capture -> arrival."""

    kind: Literal["matcher", "oracle"] = "matcher"
    latency_s: NonNeg = 0.2
    oracle: Oracle = Oracle()


class PriorSection(Section):
    """`init = "prior"`: the estimator starts from the truth plus an error drawn from these
    1-sigma values (stream "estimator.init") and is told these sigmas. `position_sigma_m` is
    one number or (north, east, down).

    `horizontal_offset_m`: instead of a drawn horizontal error, put the prior exactly this far
    from the truth (a kidnapped start), toward `offset_bearing_deg` (clockwise from north) or,
    unset, a bearing drawn uniformly from the seed (stream "estimator.init.offset"); the
    vertical error is still drawn. State a `position_sigma_m` that covers it.
    `heading_offset_deg`: likewise the prior heading exactly this far from the true one
    (clockwise positive) instead of drawn; its stated sigma is `attitude_sigma_rad[2]`, which
    need not cover it (a compass or an operator that is confidently wrong)."""

    position_sigma_m: Pos | Annotated[list[Pos], Field(min_length=3, max_length=3)] = 5.0
    velocity_sigma_mps: Pos = 0.5
    attitude_sigma_rad: Annotated[list[Annotated[float, Field(gt=0.0, le=math.pi)]], Field(min_length=3, max_length=3)] = [
        0.02, 0.02, 0.05]
    horizontal_offset_m: NonNeg | None = None
    offset_bearing_deg: float | None = None
    heading_offset_deg: Annotated[float, Field(ge=-180.0, le=180.0)] | None = None

    @model_validator(mode="after")
    def _offset(self):
        if self.offset_bearing_deg is not None and self.horizontal_offset_m is None:
            raise ValueError("offset_bearing_deg: only applies with horizontal_offset_m")
        return self


_ESTIMATOR_EXCLUDE = ("imu", "init", "gate", "earth_rate_ned")
_EstimatorBase = component_section(
    "_EstimatorBase", (EstimatorConfig, _ESTIMATOR_EXCLUDE), doc="", base=Section,
    max_latency_s=(NonNeg | None, None),
)
GpsInitSection = component_section("GpsInitSection", (GpsInit, ()), doc="nav.estimators.GpsInit.")
GateSection = component_section("GateSection", (GateConfig, ()), doc="nav.estimators.GateConfig.")
GtsamSection = component_section("GtsamSection", (GtsamConfig, ()), doc="nav.estimators.GtsamConfig.")


class Estimator(_EstimatorBase):  # type: ignore[valid-type,misc]
    """The estimator (`gtsam`, default, or `ekf`), how it starts (`gps`: aligned from the
    first GPS fixes; `prior`: see PriorSection), whether it models the Earth's rotation (the
    simulated gyros are inertial), and nav.estimators.EstimatorConfig's scalar settings at
    this level. `max_latency_s` unset: the largest fix latency plus a margin."""

    name: Literal["gtsam", "ekf"] = "gtsam"
    init: Literal["gps", "prior"] = "gps"
    earth_rate: bool = True
    prior: PriorSection = PriorSection()
    gps_init: GpsInitSection = GpsInitSection()  # type: ignore[valid-type]
    gate: GateSection = GateSection()  # type: ignore[valid-type]
    gtsam: GtsamSection | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _check(self):
        if self.name != "gtsam" and self.gtsam is not None:
            raise ValueError(f"gtsam: only applies to name = 'gtsam' (this is {self.name!r})")
        for name in ("horizontal_offset_m", "heading_offset_deg"):
            if self.init != "prior" and getattr(self.prior, name) is not None:
                raise ValueError(f"prior.{name}: only applies with init = 'prior' (this is {self.init!r})")
        try:  # EstimatorConfig's own range checks (imu and init are placeholders here)
            self.config(IMU_PRESETS[DEFAULT_IMU], GpsInit(), self.max_latency_s or 0.0)
        except OrthonavError as exc:
            raise ValueError(_strip_prefix(str(exc), type(self).model_fields)) from None
        return self

    def gtsam_config(self) -> GtsamConfig | None:
        if self.name != "gtsam":
            return None
        return (self.gtsam or GtsamSection()).build(GtsamConfig)

    def config(self, imu: ImuNoise, init: Any, max_latency_s: float,
               earth_rate_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> EstimatorConfig:
        """The EstimatorConfig for `imu` and `init` with this section's settings."""
        names = [n for n in _fields_of(EstimatorConfig, _ESTIMATOR_EXCLUDE) if n != "max_latency_s"]
        return build_dataclass(EstimatorConfig, self, names, imu=imu, init=init, max_latency_s=max_latency_s,
                               gate=self.gate.build(GateConfig), earth_rate_ned=earth_rate_ned)


SearchSection = component_section("SearchSection", (RelocalizerConfig, ()), doc="matcher.relocalize.RelocalizerConfig.")


class Relocalization(Section):
    """Relocalization in the loop (matcher fix source). The localizer searches by itself
    whenever the prior's ±nσ region outgrows one crop (`matcher.localizer.relocalize`), with
    the settings in `search`. With `enabled` (the default; `false` turns it off), the runner
    also acts on the estimator's signal
    (`estimator.fix_timeout_s` without an accepted fix, or a horizontal 1σ above
    `estimator.max_horizontal_sigma_m`): after a fix timeout the estimator's covariance has
    outlived its last fix and may be far too small, so the prior handed to the localizer is
    widened to at least `search_sigma_m` (1σ, horizontal) and the resulting fix carries that
    sigma (`AbsoluteFix.prior_sigma_m`): the estimator gates it against its covariance widened
    the same way and, if it passes, adopts the widening (nav.estimators.fusion). Every frame
    that was a relocalization attempt is counted in metrics.json and recorded as a
    "relocalization" event."""

    enabled: bool = True
    search_sigma_m: Pos = 150.0
    search: SearchSection = SearchSection()  # type: ignore[valid-type]


class Faults(Section):
    """Injected faults. On every fix (matcher or oracle), each from its own stream:
    `outlier_rate` of them moved `outlier_magnitude_m` in a random horizontal direction;
    `fix_bias_ne_m` added to all (a misregistered map); `dropout_probability` dropped, and
    all inside `dropout_windows` or inside random bursts (`burst_rate_per_min` starts of
    `burst_duration_s`); `extra_latency_s` + uniform [0, `latency_jitter_s`] added to the
    arrival. On the camera: `clouds` coverage per frame. On the world: `appearance_shift`
    applied once to the rendered map (a preset name or an effects table)."""

    outlier_rate: Fraction = 0.0
    outlier_magnitude_m: NonNeg = 50.0
    fix_bias_ne_m: Pair = [0.0, 0.0]
    dropout_probability: Fraction = 0.0
    dropout_windows: list[Window] = []
    burst_rate_per_min: NonNeg = 0.0
    burst_duration_s: NonNeg = 0.0
    extra_latency_s: NonNeg = 0.0
    latency_jitter_s: NonNeg = 0.0
    clouds: Fraction = 0.0
    appearance_shift: EffectsValue | None = None

    @model_validator(mode="after")
    def _windows(self):
        for i, (t0, t1) in enumerate(self.dropout_windows):
            if not (math.isfinite(t0) and t1 > t0):
                raise ValueError(f"dropout_windows[{i}]: expected [t_start, t_end] with t_end > t_start, got {[t0, t1]}")
        return self


class AutopilotSection(Section):
    """Who flies the aircraft. "builtin": orthonav's own autopilot (the default). "ardupilot": a
    real ArduPilot SITL (ArduPlane for a fixed-wing; ArduCopter for the F450, flown motor by motor
    from the ground under the route's start at a 1200 Hz physics step) started as a child
    process, our JSBSim its physics through ArduPilot's JSON interface, the route uploaded as its
    mission (a copter's take-off first, `laps` times round, then a loiter over its centre) and
    flown in AUTO; our GPS receiver, then during denial our estimate, reach it as GPS_INPUT
    (`fix_path` "gps_input"), or with "external_nav" (a multirotor) in denial as ODOMETRY to EKF3's
    ExternalNav source set, switched to when GPS is denied. `sitl_dir`: the folder with the SITL build (else $ORTHONAV_SITL_DIR, else
    shared/sitl beside the project). `params`: ArduPilot parameters set on top of those orthonav
    applies. `speedup`: ArduPilot's own cap on its pace (the pair runs in lockstep, as fast as
    both can); `ready_timeout_s`: simulated seconds for its EKF to use GPS."""

    kind: Literal["builtin", "ardupilot"] = "builtin"
    sitl_dir: str | None = None
    fix_path: Literal["gps_input", "external_nav"] = "gps_input"
    laps: Annotated[int, Field(ge=1)] = 2
    speedup: Pos = 20.0
    ready_timeout_s: Pos = 120.0
    params: dict[str, float] = {}


class Termination(Section):
    """When a run stops early (besides leaving the map and a solver failure): `lost_error_m`,
    the horizontal error of the estimate against the truth (the simulator's judgement, never
    fed back); `min_height_agl_m`, a crash."""

    lost_error_m: Pos = 500.0
    min_height_agl_m: NonNeg = 2.0


class Record(Section):
    """What goes into flight.mcap and flight.rrd. Estimates and truth at `rate_hz`; IMU,
    GPS, baro, heading and fixes always; every `camera_every_n`-th camera frame; with `overlays`
    a match overlay for every localization attempt that got as far as matching."""

    enabled: bool = True
    rate_hz: Pos = 10.0
    camera_every_n: Annotated[int, Field(ge=0)] = 1  # 0: no frames
    image_format: Literal["png", "jpeg"] = "png"
    overlays: bool = True  # match overlays (frame | crop, inliers green) as CompressedImage
    rerun: bool = True
    start_utc: str = DEFAULT_START_UTC  # t = 0 as MCAP log time (ISO 8601 with a zone); fixed, so runs repeat

    @field_validator("start_utc")
    @classmethod
    def _utc(cls, v: str) -> str:
        try:
            utc_ns(v)
        except LogError as exc:
            raise ValueError(str(exc).removeprefix("start_utc: ")) from None
        return v


class Scenario(Section):
    """A closed-loop GPS-denied run (see the module docstring and scenarios/*.toml)."""

    name: str
    description: str = ""
    duration_s: Pos
    seed: Annotated[int, Field(ge=0)] = 0
    vehicle: Vehicle = Vehicle()
    map: MapSection
    route: RouteSection
    sensors: Sensors = Sensors()
    gps_denial: GpsDenial = GpsDenial()
    camera: Camera = Camera()  # type: ignore[valid-type]
    matcher: MatcherSection = MatcherSection()
    fix_source: FixSource = FixSource()
    relocalization: Relocalization = Relocalization()
    estimator: Estimator = Estimator()
    faults: Faults = Faults()
    autopilot: AutopilotSection = AutopilotSection()
    termination: Termination = Termination()
    record: Record = Record()

    @model_validator(mode="after")
    def _consistent(self):
        windows = self.gps_denial.windows
        if self.autopilot.kind == "ardupilot":
            spec = VEHICLES[self.vehicle.aircraft]
            if spec.kind == "multirotor" and spec.name not in MOTOR_INPUTS:
                raise ValueError(f"autopilot.kind: 'ardupilot' flies a multirotor (ArduCopter) motor by motor; our JSBSim model of "
                                 f"{spec.name} takes no per-motor inputs (multirotors ArduCopter can fly: {sorted(MOTOR_INPUTS)})")
            if self.autopilot.fix_path == "external_nav" and spec.kind != "multirotor":
                raise ValueError("autopilot.fix_path: 'external_nav' (ODOMETRY to EKF3's ExternalNav) is for a multirotor; "
                                 "ArduPilot does not support non-GPS navigation for a conventional plane: use 'gps_input'")
            if self.sensors.gps.rate_hz < 10.0:
                raise ValueError(f"sensors.gps.rate_hz: ArduPilot in the loop gets GPS_INPUT at the receiver's rate, which must be "
                                 f"10 Hz or more (at 5 Hz ArduPlane 4.7 in lockstep calls the GPS unhealthy and will not arm); "
                                 f"got {self.sensors.gps.rate_hz} Hz")
        if self.estimator.init == "gps" and windows:
            need = self.estimator.gps_init.min_span_s + self.estimator.gps_init.min_fixes / self.sensors.gps.rate_hz
            if windows[0][0] < need:
                raise ValueError(
                    f"estimator.init: 'gps' aligns from about {need:.1f} s of GPS, but gps_denial.windows[0] starts "
                    f"at {windows[0][0]} s; start later or use init = 'prior'"
                )
        return self

    def _clip(self, windows: list[list[float]]) -> list[tuple[float, float]]:
        end = self.duration_s + 1.0
        return [(t0, min(t1, end)) for t0, t1 in windows if t0 < self.duration_s]

    def denial_windows(self) -> list[tuple[float, float]]:
        """Denial windows within the run (an `inf` end becomes just past duration_s)."""
        return self._clip(self.gps_denial.windows)

    def dropout_windows(self) -> list[tuple[float, float]]:
        return self._clip(self.faults.dropout_windows)

    def as_run(self) -> dict:
        """The scenario as plain JSON-safe data, windows clipped to the run (no `inf`): what a
        recording stores, and what `scenarios.loader.scenario_from_dict` reads back."""
        data = self.model_dump(mode="python")
        data["gps_denial"]["windows"] = [list(w) for w in self.denial_windows()]
        data["faults"]["dropout_windows"] = [list(w) for w in self.dropout_windows()]
        return data
