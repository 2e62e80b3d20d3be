"""The site config's schema: pydantic v2 models, unknown keys are errors (loading: :mod:`pipeline.config`).

Every section that configures a stage is generated from that stage's own frozen
parameter type in ``stages/`` (:func:`stage_section`): its keys are the dataclass's
fields with their types and defaults, the dataclass's own checks run during
validation, and ``section.params()`` gives the dataclass back. Sections may add keys
of their own that only the pipeline uses (where a fit runs, which file is its mask).

================  =====================================================
section           parameter type
================  =====================================================
cameras.*.bracket :class:`stages.hdr.BracketParams`
probe             :class:`stages.unwrap_geometry.ProbeGeometry` (less the sphere)
probe.detect      :class:`stages.unwrap_detect.DetectParams`
classify          :class:`stages.classify.ClassifyThresholds`
pairing           :class:`stages.pair.PairParams`
fit               :class:`stages.fit.FitParams` (``model: kernels``)
fit.smooth        :class:`stages.smooth.SmoothParams` (``model: smooth``)
render            :class:`stages.relight.RenderParams`
export            :class:`stages.video.VideoParams`
================  =====================================================
"""

from __future__ import annotations

import dataclasses
import typing
from datetime import datetime, timedelta, timezone as dt_timezone
from pathlib import Path
from typing import Annotated, Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator

from pipeline.capture.settings import CaptureSettings, Duration
from pipeline.jsonable import jsonable
from pipeline.shipped import SHIPPED_MAPS
from stages.classify import ClassifyThresholds
from stages.errors import RelumeError
from stages.fit import FitParams
from stages.fit.params import TILE_SIZE
from stages.hdr import BracketParams
from stages.pair import PairParams
from stages.relight import RenderParams
from stages.solar import bearing_to_longitude
from stages.smooth import SmoothParams
from stages.unwrap_detect import DetectParams
from stages.unwrap_geometry import MAX_PROBE_PX, ProbeGeometry
from stages.transport import MODEL_NAMES
from stages.video import VideoParams

__all__ = ["Config", "CameraConfig", "ProbeConfig", "PairingConfig", "FitConfig", "RenderConfig",
           "StudyConfig", "StudySetting", "ExportConfig", "IngestConfig", "DemoConfig",
           "BarsSequence", "RotationSequence", "HeldoutSequence", "SphereConfig",
           "stage_section",
           "DEPRECATED_KEYS", "REMOVED_KEYS"]

#: Keys renamed to their parameter's name: (section path, old key) -> new key. The old key
#: is still read, with a deprecation message naming the new one (:mod:`pipeline.config`).
DEPRECATED_KEYS: dict[tuple[tuple[str, ...], str], str] = {
    (("pairing",), "offset_search_s"): "search_s",
    (("export",), "quality"): "crf",
    (("export",), "tonemap"): "operator",
}
#: Keys that no longer exist: (section path, key) -> why. An old config holding one still
#: loads: the key is dropped with a warning saying why (:mod:`pipeline.config`).
REMOVED_KEYS: dict[tuple[tuple[str, ...], str], str] = {
    (("fit", "smooth"), "seed"): "the smooth fit draws no random numbers (the key changed nothing "
                                 "but the parameter hash)",
}


#: Largest magnitude of any number in the config: beyond it no setting means anything (the
#: stages' own parameter types bound their fields more tightly where cost or sense demands).
MAX_CONFIG_NUMBER = 1e10


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _bounded_numbers(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key, value in data.items():
                if _too_large(value):
                    raise ValueError(f"{key}: expected numbers of at most {MAX_CONFIG_NUMBER:g} in size")
        return data


def _too_large(value: Any) -> bool:
    """True when ``value`` is, or a list holds, a number over :data:`MAX_CONFIG_NUMBER` (a
    mapping is a section: it checks its own)."""
    if isinstance(value, (list, tuple)):
        return any(_too_large(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool) and \
        not abs(value) <= MAX_CONFIG_NUMBER


class SiteConfig(_Strict):
    """Where the site is; used for the solar position and the lat-long map's orientation."""

    name: str = Field(min_length=1, description="site name (reports, logs)")
    latitude_deg: float = Field(ge=-90, le=90, description="degrees north")
    longitude_deg: float = Field(ge=-180, le=180, description="degrees east")
    north_heading_deg: float = Field(0.0, ge=-360, le=360, description=(
        "compass bearing of the world +z axis (the lat-long map's centre column): 0 = +z points "
        "north, 90 = +z points east"))


class PathsConfig(_Strict):
    """Where captures arrive and where relume writes (see :mod:`pipeline.workdir`)."""

    inbox: Path = Field(description="root of the inbox; each camera's captures under <inbox>/<folder>")
    work: Path = Field(description="work directory: catalog, outputs, logs, locks")


def _dataclass_fields(cls: type, only: tuple[str, ...] | None = None) -> dict[str, tuple[Any, Any]]:
    """pydantic field definitions mirroring a stage dataclass (types and defaults)."""
    hints = typing.get_type_hints(cls)
    out: dict[str, tuple[Any, Any]] = {}
    for f in dataclasses.fields(cls):
        if only is not None and f.name not in only:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = Field(default_factory=f.default_factory)
        else:
            default = ...
        out[f.name] = (hints[f.name], default)
    return out


def stage_section(cls: type, doc: str, base: type[_Strict] | None = None, *,
                  exclude: tuple[str, ...] = ()) -> type[_Strict]:
    """A strict section with ``cls``'s fields (less ``exclude``) plus ``base``'s own keys.

    The section's ``params()`` builds ``cls`` from its fields (the excluded ones are the
    pipeline's to supply, e.g. a detected sphere); validation builds it once, so the
    dataclass's own checks report at load time. ``cls`` is kept as ``param_type``.
    """
    base = base or _Strict
    own = [f.name for f in dataclasses.fields(cls) if f.name not in exclude]

    def params(self, **extra):
        return cls(**{k: getattr(self, k) for k in own}, **extra)

    def check(self):
        if not exclude:
            try:
                self.params()
            except (RelumeError, ValueError, TypeError) as exc:
                raise ValueError(str(exc)) from None
        return self

    fields = {k: v for k, v in _dataclass_fields(cls).items() if k not in exclude}
    model = create_model(f"{cls.__name__}Config", __base__=base, __doc__=doc,
                         __validators__={"_stage_check": model_validator(mode="after")(check)},
                         **fields)
    model.params = params
    model.param_type = cls
    return model


BracketConfig = stage_section(BracketParams, "Settings of stages.hdr.merge_brackets for this camera.")

class CameraConfig(_Strict):
    """One camera's captures: where they are, how to read their time, how to merge brackets."""

    folder: Path | None = Field(None, description="capture folder; default <paths.inbox>/<camera name>; "
                                                  "relative paths are under paths.inbox")
    patterns: tuple[str, ...] = Field(
        ("*.exr", "*.hdr", "*.bracket.json"), min_length=1,
        description="glob patterns (any depth) of captures; brackets are found by their sidecar")
    timezone: str = Field("UTC", description="IANA zone of the camera clock, e.g. 'Europe/Zurich'")
    filename_time_pattern: str | None = Field(
        None, description="strptime pattern matched against the file stem, e.g. 'sky_%Y%m%d_%H%M%S'")
    bracket: BracketConfig = Field(default_factory=BracketConfig)
    response: Literal["linear"] | Path = Field(
        "linear", description="'linear' or a .npy/.csv inverse response curve, (K,) or (K, 3)")
    capture: CaptureSettings | None = Field(None, description="OAK capture settings (relume capture)")

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        try:
            ZoneInfo(value)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown IANA time zone {value!r} (e.g. 'UTC', 'Europe/Zurich')") from None
        return value

    @field_validator("patterns")
    @classmethod
    def _capture_patterns(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        useless = [p for p in value if "/" in p or not p.lower().endswith(("*", *CAPTURE_SUFFIXES))]
        if useless:
            raise ValueError(f"patterns {useless} match no capture: a pattern is matched against "
                             f"file names (no '/') and must end in {', '.join(CAPTURE_SUFFIXES)} or '*'")
        return value

    @field_validator("filename_time_pattern")
    @classmethod
    def _full_time_pattern(cls, value: str | None) -> str | None:
        if value is not None and not _round_trips(value):
            raise ValueError(f"{value!r} cannot give a capture time: a strptime pattern of the file "
                             "stem with the date and time to the minute (%Y or %y, %m, %d or %j, "
                             "%H, %M), e.g. 'sky_%Y%m%d_%H%M%S'")
        return value


#: Names a capture file can end in (pipeline.captures: HDR files and bracket sidecars).
CAPTURE_SUFFIXES = (".exr", ".hdr", ".bracket.json")
#: A time every filename pattern must write and read back (to the minute).
_SAMPLE_TIME = datetime(2026, 6, 1, 12, 34, 56, tzinfo=dt_timezone.utc)


def _round_trips(pattern: str) -> bool:
    """True when ``pattern`` writes a sample time into a file stem and reads it back to the minute."""
    try:
        parsed = datetime.strptime(_SAMPLE_TIME.strftime(pattern), pattern)
    except ValueError:
        return False
    return "/" not in pattern and parsed.timetuple()[:5] == _SAMPLE_TIME.timetuple()[:5]


class CamerasConfig(_Strict):
    sky: CameraConfig = Field(description="the camera filming the chrome sphere")
    city: CameraConfig = Field(description="the camera filming the scene")

class SphereConfig(_Strict):
    """The chrome sphere's image position, in pixels of the sky capture."""

    centre_x: float = Field(ge=0, le=MAX_PROBE_PX)
    centre_y: float = Field(ge=0, le=MAX_PROBE_PX)
    radius: float = Field(gt=1, le=MAX_PROBE_PX)

DetectConfig = stage_section(DetectParams, "Site probe calibration (stages.unwrap_detect.DetectParams).")


class _ProbeExtra(_Strict):
    sphere: Literal["detect"] | SphereConfig = Field(
        "detect", description="'detect' (the site's calibration, found once from many frames and "
                              "kept in the catalog; relume calibrate) or a pinned centre/radius")
    detect: DetectConfig = Field(default_factory=DetectConfig,
                                 description="settings of the site calibration and per-frame rim check")
    view_bearing_deg: float | None = Field(None, ge=-360, le=360, description=(
        "compass bearing the probe camera looks towards (camera -> sphere), degrees clockwise from "
        "true north: 0 = it looks north, standing south of the sphere. Sets heading_deg (a world "
        "longitude) through site.north_heading_deg; give one of the two"))
    latlong_height: int = Field(64, ge=4, le=4096, description="output map height (width = 2x)")
    supersample: int = Field(4, ge=1, le=16, description="sub-samples per output pixel per axis")
    reflectance: float = Field(1.0, gt=0, le=1, description="mirror reflectance of the sphere")
    occlusion_mask: Path | None = Field(None, description="lat-long mask image of the camera's "
                                                          "reflection (non-zero = occluded)")
    fill_method: Literal["telea", "ns", "pushpull"] = Field(
        "telea", description="hole filling: OpenCV inpainting (telea, ns) or push-pull")

    def geometry(self, centre_x: float, centre_y: float, radius: float) -> ProbeGeometry:
        """The section as :class:`stages.unwrap_geometry.ProbeGeometry` for a sphere at (cx, cy, r)
        px."""
        return self.params(centre_x=centre_x, centre_y=centre_y, radius=radius)

    @model_validator(mode="after")
    def _camera_ok(self):
        # A detected sphere is only known per frame; a nominal one lets the dataclass check
        # the camera fields now, before any work starts.
        sphere = self.sphere if isinstance(self.sphere, SphereConfig) else SphereConfig(
            centre_x=0.0, centre_y=0.0, radius=100.0)
        try:
            self.geometry(sphere.centre_x, sphere.centre_y, sphere.radius)
        except RelumeError as exc:
            raise ValueError(str(exc)) from None
        return self


ProbeConfig = stage_section(
    ProbeGeometry, "The light probe: sphere geometry, probe camera model "
                   "(stages.unwrap_geometry.ProbeGeometry), lat-long output and occlusion fill.", _ProbeExtra,
    exclude=("centre_x", "centre_y", "radius"))
PairingConfig = stage_section(PairParams, "Sky <-> city pairing by timestamp (stages.pair.PairParams).")
ClassifyConfig = stage_section(ClassifyThresholds, "Frame classification thresholds (stages.classify).")
SmoothConfig = stage_section(SmoothParams, "Shared smooth transport model (stages.smooth.SmoothParams).")


class _FitExtra(_Strict):
    model: Literal[MODEL_NAMES] = Field(
        MODEL_NAMES[0], description="'smooth': the shared smooth transport model (fit.smooth); "
                                    "'kernels': the paper's per-pixel kernels (the other fit keys)")
    smooth: SmoothConfig = Field(default_factory=SmoothConfig,
                                 description="settings of the smooth model")
    tile_size: int = Field(TILE_SIZE, ge=1, le=4096, description="tile edge in city pixels (unit of work and "
                                                        "checkpoint)")
    workers: int = Field(2, ge=1, le=256, description="LocalCluster worker processes")
    threads_per_worker: int = Field(1, ge=1, le=256)
    scheduler: str | None = Field(None, description="address of an existing Dask scheduler "
                                                    "(tcp://host:8786); None: a LocalCluster")
    holdout_fraction: float = Field(0.15, ge=0, lt=1, description=(
        "share of the usable pairs kept out of the fit for validation (evenly spaced in time)"))
    holdout_pairs: int | None = Field(None, ge=0, le=1_000_000, description="exact number of held-out pairs "
                                                              "(overrides holdout_fraction)")
    refine_min_new_pairs: int = Field(10, ge=1, le=1_000_000, description="ingest refines the field when at least "
                                                            "this many new usable pairs arrived")
    mask: Path | None = Field(None, description="city-sized mask image: non-zero = fit this pixel "
                                                "(paper §6); None: pixels that vary")


FitConfig = stage_section(FitParams, "Kernel fit (stages.fit.FitParams) and how it is distributed.",
                          _FitExtra)

class BarsSequence(_Strict):
    """A bar of light sliding across the sky (paper Figures 6 and 9; stages.lights.sliding_bars)."""

    kind: Literal["bars"]
    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    orientation: Literal["vertical", "horizontal"] = "vertical"
    width_deg: float | None = Field(None, gt=0, le=360, description="default: the paper's 100/1024 turn")
    positions: int = Field(32, ge=1, le=10_000)
    value: float = Field(1.0, gt=0)
    soft_edge_px: float = Field(0.0, ge=0, le=4096)


class RotationSequence(_Strict):
    """An HDR map turned through a full circle in azimuth (stages.lights.azimuth_sweep)."""

    kind: Literal["rotation"]
    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    map: str = Field(description="a shipped map (city, courtyard, forest, sunset) or an EXR path")
    steps: int = Field(16, ge=1, le=10_000)
    scale: float = Field(1.0, gt=0, description="radiance multiplier")


class HeldoutSequence(_Strict):
    """The held-out captured skies (fit.holdout_pairs): predicted vs actual city frames."""

    kind: Literal["heldout"]
    name: str = Field("heldout", pattern=r"^[A-Za-z0-9_-]+$")


Sequence = Annotated[BarsSequence | RotationSequence | HeldoutSequence, Field(discriminator="kind")]

class _RenderExtra(_Strict):
    sequences: tuple[Sequence, ...] = Field(
        (BarsSequence(kind="bars", name="bars"), HeldoutSequence(kind="heldout")))

    @field_validator("sequences")
    @classmethod
    def _unique_names(cls, value: tuple) -> tuple:
        names = [s.name for s in value]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"sequence names must be unique, repeated: {dup}")
        return value


RenderConfig = stage_section(RenderParams, "What the render stage relights (stages.relight.RenderParams).",
                             _RenderExtra)

#: The study's fit settings: these FitParams fields, the rest from the run's fit.
STUDY_FIELDS = ("kernels", "split", "tolerance")


class StudySetting(create_model("_StudyFields", __base__=_Strict,
                                **{**_dataclass_fields(FitParams, STUDY_FIELDS), "kernels": (int, ...)})):
    """One point of the report's speed-against-error study: the run's fit with these changed
    (fields of :class:`stages.fit.FitParams`)."""

    @model_validator(mode="after")
    def _valid_fit(self):
        try:
            FitParams(**self.model_dump())
        except RelumeError as exc:
            raise ValueError(str(exc)) from None
        return self

class StudyConfig(_Strict):
    """The report's validation studies on a crop of the city (pipeline.study): held-out error
    against the number of training frames (paper Figure 7) and speed against error."""

    enabled: bool = Field(False, description="off by default: the study refits the crop a dozen "
                                             "times (minutes on a real site); the demo turns it on")
    crop_px: int = Field(48, ge=1, le=4096, description="edge of the centred square crop, city pixels "
                                               "(clipped to the image)")
    training_frames: tuple[Annotated[int, Field(ge=1, le=1_000_000)], ...] = Field(
        (25, 50, 75, 100, 150, 200), description="training-set sizes; sizes above the run's "
                                                 "training pairs are dropped, all of them are added")
    seed: int = Field(0, description="seed of the phase of the evenly spaced training subsets")
    settings: tuple[StudySetting, ...] = Field(
        (StudySetting(kernels=5), StudySetting(kernels=10), StudySetting(kernels=25),
         StudySetting(kernels=5, split="exhaustive"), StudySetting(kernels=10, split="exhaustive"),
         StudySetting(kernels=25, tolerance=0.02)),
        description="fit settings timed on all training pairs")

class _ExportExtra(_Strict):
    report: bool = True
    study: StudyConfig = StudyConfig()


ExportConfig = stage_section(VideoParams, "Videos and the report (stages.video.VideoParams).", _ExportExtra)

class IngestConfig(_Strict):
    settle: Duration = Field(timedelta(seconds=10),
                             description="a file counts as complete when unmodified this long")
    temp_suffixes: tuple[str, ...] = (".tmp", ".part", ".partial", ".crdownload", ".swp")
    lock_timeout: Duration = Field(timedelta(seconds=60), description="longest wait for another run's lock")
    watch_interval: Duration = Field(timedelta(seconds=60), description="polling interval of relume watch")
    origin: str = Field("inbox", description="recorded as each capture's origin")


class DemoConfig(_Strict):
    """The built-in synthetic site (pipeline.demo_site), written into an empty inbox."""

    seed: int = 2004
    options: dict[str, Any] = Field(default_factory=dict,
                                    description="keyword arguments of pipeline.demo_site.write_demo_site")

    @field_validator("options")
    @classmethod
    def _known_options(cls, value: dict[str, Any]) -> dict[str, Any]:
        import inspect

        from pipeline.demo_site import write_demo_site

        known = set(inspect.signature(write_demo_site).parameters) - {"root", "seed"}
        unknown = sorted(set(value) - known)
        if unknown:
            raise ValueError(f"unknown option(s) {unknown}; expected some of {sorted(known)}")
        return value


class Config(_Strict):
    """A whole site config (see configs/site-example.yaml for every key, documented)."""

    site: SiteConfig
    paths: PathsConfig
    cameras: CamerasConfig
    probe: ProbeConfig
    classify: ClassifyConfig = Field(default_factory=ClassifyConfig)
    pairing: PairingConfig = Field(default_factory=PairingConfig)
    fit: FitConfig = Field(default_factory=FitConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
    export: ExportConfig = Field(default_factory=ExportConfig)
    ingest: IngestConfig = IngestConfig()
    demo: DemoConfig | None = None

    @model_validator(mode="before")
    @classmethod
    def _heading_from_bearing(cls, data: Any) -> Any:
        """``probe.view_bearing_deg`` (a compass bearing) -> ``probe.heading_deg`` (a world
        longitude), with ``site.north_heading_deg``; both given must agree."""
        probe = data.get("probe") if isinstance(data, dict) else None
        bearing = probe.get("view_bearing_deg") if isinstance(probe, dict) else None
        site = data.get("site") if isinstance(data, dict) else None
        north = site.get("north_heading_deg", 0.0) if isinstance(site, dict) else 0.0
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (bearing, north)):
            return data  # absent, or the fields' own validation names the bad value
        heading = float(bearing_to_longitude(bearing, north))
        given = probe.get("heading_deg")
        if given is not None and not (isinstance(given, (int, float)) and
                                      abs((given - heading + 180.0) % 360.0 - 180.0) < 1e-6):
            raise ValueError(
                f"probe.view_bearing_deg {bearing} (compass bearing) and probe.heading_deg {given} (world "
                f"longitude) disagree: with site.north_heading_deg {north} that bearing is heading_deg "
                f"{heading:.4g}; give one of the two")
        return {**data, "probe": {**probe, "heading_deg": heading}}

    def camera_folder(self, camera: str) -> Path:
        """Absolute capture folder of ``camera`` ("sky" or "city")."""
        cam = getattr(self.cameras, camera)
        folder = cam.folder if cam.folder is not None else Path(camera)
        return folder if folder.is_absolute() else self.paths.inbox / folder

    def resolved(self) -> dict[str, Any]:
        """The config as plain JSON data (written into each run's record; durations in
        seconds, so ``Config.model_validate(config.resolved())`` gives the config back)."""
        return jsonable(self.model_dump(mode="python"))

