"""The site config: YAML validated by pydantic v2 models (unknown keys are errors).

:func:`load_config` reads a YAML file, follows its ``include:`` (a file or a list,
relative to the including file; the included files are deep-merged first, the
including file's keys override: mappings merge key by key, lists and scalars are
replaced), validates the result against :class:`Config` and resolves every relative
path against **the folder of the config file named on the command line** (not the
CWD), so a crontab entry works from any directory.

Every error is a :class:`~pipeline.errors.ConfigError` whose lines name the key path
(``cameras.sky.timezone``), the value that arrived and what was expected, raised
before any work starts.

Sections that configure a pure stage are built from that stage's own dataclass
(``classify`` from :class:`stages.classify.ClassifyThresholds`, ``fit`` from
:class:`stages.fit.FitParams`), so the config never drifts from the code; the
dataclass's own checks run during validation.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import yaml
from pydantic import (BaseModel, ConfigDict, Field, ValidationError, create_model, field_validator,
                      model_validator)

from pipeline.capture.settings import CaptureSettings, Duration
from pipeline.errors import ConfigError
from pipeline.jsonable import jsonable
from pipeline.shipped import SHIPPED_MAPS
from stages.classify import ClassifyThresholds
from stages.errors import RelumeError
from stages.fit import FitParams
from stages.smooth import SmoothParams
from stages.tonemap import OPERATORS
from stages.unwrap_detect import DetectParams
from stages.unwrap_geometry import ProbeGeometry

__all__ = ["Config", "load_config", "deep_merge", "CameraConfig", "ProbeConfig", "PairingConfig",
           "FitConfig", "RenderConfig", "StudyConfig", "StudySetting", "ExportConfig", "IngestConfig",
           "DemoConfig"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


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


class BracketConfig(_Strict):
    """Settings of :func:`stages.hdr.merge_brackets` for this camera."""

    low: float = Field(0.01, ge=0, lt=1, description="raw values <= low are below the noise floor")
    high: float = Field(0.95, gt=0, le=1, description="raw values >= high are clipped")
    read_noise: float = Field(0.002, ge=0, description="read-noise std, full-scale units")
    shot_noise: float = Field(0.002, ge=0, description="photon-noise variance per unit value")
    fit: Literal["origin", "line"] = "origin"

    @model_validator(mode="after")
    def _ordered(self) -> BracketConfig:
        if self.low >= self.high:
            raise ValueError(f"need low < high, got low={self.low}, high={self.high}")
        return self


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
    bracket: BracketConfig = BracketConfig()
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


class CamerasConfig(_Strict):
    sky: CameraConfig = Field(description="the camera filming the chrome sphere")
    city: CameraConfig = Field(description="the camera filming the scene")


def _dataclass_fields(cls: type) -> dict[str, tuple[Any, Any]]:
    """pydantic field definitions mirroring a stage dataclass (types and defaults)."""
    hints = typing.get_type_hints(cls)
    out: dict[str, tuple[Any, Any]] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = Field(default_factory=f.default_factory)
        else:
            default = ...
        out[f.name] = (hints[f.name], default)
    return out


def _stage_section(cls: type, base: type[_Strict], doc: str) -> type[_Strict]:
    """A strict model with ``cls``'s fields plus ``base``'s, checked by ``cls`` itself."""

    def _check(self):
        try:
            _params(self, cls, base)
        except (RelumeError, ValueError, TypeError) as exc:
            raise ValueError(str(exc)) from None
        return self

    return create_model(f"{cls.__name__}Config", __base__=base, __doc__=doc,
                        __validators__={"_stage_check": model_validator(mode="after")(_check)},
                        **_dataclass_fields(cls))


def _params(section: BaseModel, cls: type, base: type[BaseModel]):
    """The stage dataclass ``cls`` built from the section's fields that ``base`` does not add."""
    own = set(base.model_fields)
    return cls(**{k: getattr(section, k) for k in type(section).model_fields if k not in own})


class _DetectExtra(_Strict):
    def params(self) -> DetectParams:
        """The section as the stage's :class:`~stages.unwrap_detect.DetectParams`."""
        return _params(self, DetectParams, _DetectExtra)


DetectConfig = _stage_section(DetectParams, _DetectExtra,
                              "Site probe calibration (stages.unwrap_detect.DetectParams).")


class SphereConfig(_Strict):
    """The chrome sphere's image position, in pixels of the sky capture."""

    centre_x: float
    centre_y: float
    radius: float = Field(gt=0)


class _ProbeExtra(_Strict):
    sphere: Literal["detect"] | SphereConfig = Field(
        "detect", description="'detect' (the site's calibration, found once from many frames and "
                              "kept in the catalog; relume calibrate) or a pinned centre/radius")
    detect: DetectConfig = Field(default_factory=DetectConfig,
                                 description="settings of the site calibration and per-frame rim check")
    latlong_height: int = Field(64, ge=4, le=4096, description="output map height (width = 2x)")
    supersample: int = Field(4, ge=1, le=16, description="sub-samples per output pixel per axis")
    reflectance: float = Field(1.0, gt=0, le=1, description="mirror reflectance of the sphere")
    occlusion_mask: Path | None = Field(None, description="lat-long mask image of the camera's "
                                                          "reflection (non-zero = occluded)")
    fill_method: Literal["telea", "ns", "pushpull"] = Field(
        "telea", description="hole filling: OpenCV inpainting (telea, ns) or push-pull")

    def geometry(self, centre_x: float, centre_y: float, radius: float) -> ProbeGeometry:
        """The section as :class:`stages.unwrap_geometry.ProbeGeometry` for a sphere at (cx, cy, r) px."""
        own = {k: getattr(self, k) for k in type(self).model_fields if k not in _ProbeExtra.model_fields}
        return ProbeGeometry(centre_x=centre_x, centre_y=centre_y, radius=radius, **own)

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


ProbeConfig = create_model(
    "ProbeConfig", __base__=_ProbeExtra,
    __doc__="The light probe: sphere geometry, probe camera model (stages.unwrap_geometry.ProbeGeometry), "
            "lat-long output and occlusion fill.",
    **{k: v for k, v in _dataclass_fields(ProbeGeometry).items()
       if k not in ("centre_x", "centre_y", "radius")})


class PairingConfig(_Strict):
    """Sky <-> city pairing by timestamp (stages.pair)."""

    tolerance_s: float = Field(30.0, gt=0, description="largest time difference after correction")
    offset_search_s: tuple[float, float] = Field(
        (-900.0, 900.0), description="range of clock offsets (city clock minus sky clock) "
                                     "searched, seconds")
    offset_override_s: float | None = Field(None, description="known offset; skips the estimate")
    step_s: float = Field(1.0, gt=0, description="offset search grid step, seconds")
    trend_window_s: float = Field(1800.0, gt=0, description="slow trend removed before correlating")
    refine: Literal["pairs", "peak"] = Field(
        "pairs", description="'pairs': cameras shoot together, refine from matched stamps; "
                             "'peak': independent schedules, keep the correlation peak")
    n_bootstrap: int = Field(50, ge=0, description="bootstrap resamples for the offset's "
                                                   "uncertainty (0: the grid step)")
    seed: int = Field(0, description="seed of the bootstrap of the offset's uncertainty")

    @field_validator("offset_search_s")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[0] >= value[1]:
            raise ValueError(f"expected [low, high] with low < high, got {list(value)}")
        return value


class _ClassifyExtra(_Strict):
    def thresholds(self) -> ClassifyThresholds:
        """The section as the stage's :class:`~stages.classify.ClassifyThresholds`."""
        return _params(self, ClassifyThresholds, _ClassifyExtra)


class _SmoothExtra(_Strict):
    def params(self) -> SmoothParams:
        """The section as the stage's :class:`~stages.smooth.SmoothParams`."""
        return _params(self, SmoothParams, _SmoothExtra)


SmoothConfig = _stage_section(SmoothParams, _SmoothExtra,
                              "Shared smooth transport model (stages.smooth.SmoothParams).")


class _FitExtra(_Strict):
    model: Literal["smooth", "kernels"] = Field(
        "smooth", description="'smooth': the shared smooth transport model (fit.smooth); "
                              "'kernels': the paper's per-pixel kernels (the other fit keys)")
    smooth: SmoothConfig = Field(default_factory=SmoothConfig,
                                 description="settings of the smooth model")
    tile_size: int = Field(32, ge=1, description="tile edge in city pixels (unit of work and checkpoint)")
    workers: int = Field(2, ge=1, description="LocalCluster worker processes")
    threads_per_worker: int = Field(1, ge=1)
    scheduler: str | None = Field(None, description="address of an existing Dask scheduler "
                                                    "(tcp://host:8786); None: a LocalCluster")
    holdout_fraction: float = Field(0.15, ge=0, lt=1, description=(
        "share of the usable pairs kept out of the fit for validation (evenly spaced in time)"))
    holdout_pairs: int | None = Field(None, ge=0, description="exact number of held-out pairs "
                                                              "(overrides holdout_fraction)")
    refine_min_new_pairs: int = Field(10, ge=1, description="ingest refines the field when at least "
                                                            "this many new usable pairs arrived")
    mask: Path | None = Field(None, description="city-sized mask image: non-zero = fit this pixel "
                                                "(paper §6); None: pixels that vary")

    def params(self) -> FitParams:
        """The kernel settings as the stage's :class:`~stages.fit.FitParams`."""
        return _params(self, FitParams, _FitExtra)

    def model_params(self) -> FitParams | SmoothParams:
        """The parameters of the configured model (``fit.model``)."""
        return self.smooth.params() if self.model == "smooth" else self.params()


ClassifyConfig = _stage_section(ClassifyThresholds, _ClassifyExtra,
                                "Frame classification thresholds (stages.classify).")
FitConfig = _stage_section(FitParams, _FitExtra,
                           "Kernel fit (stages.fit.FitParams) and how it is distributed.")


class BarsSequence(_Strict):
    """A bar of light sliding across the sky (paper Figures 6 and 9; stages.lights.sliding_bars)."""

    kind: Literal["bars"]
    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    orientation: Literal["vertical", "horizontal"] = "vertical"
    width_deg: float | None = Field(None, gt=0, le=360, description="default: the paper's 100/1024 turn")
    positions: int = Field(32, ge=1)
    value: float = Field(1.0, gt=0)
    soft_edge_px: float = Field(0.0, ge=0)


class RotationSequence(_Strict):
    """An HDR map turned through a full circle in azimuth (stages.lights.azimuth_sweep)."""

    kind: Literal["rotation"]
    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    map: str = Field(description="a shipped map (city, courtyard, forest, sunset) or an EXR path")
    steps: int = Field(16, ge=1)
    scale: float = Field(1.0, gt=0, description="radiance multiplier")


class HeldoutSequence(_Strict):
    """The held-out captured skies (fit.holdout_pairs): predicted vs actual city frames."""

    kind: Literal["heldout"]
    name: str = Field("heldout", pattern=r"^[A-Za-z0-9_-]+$")


Sequence = Annotated[BarsSequence | RotationSequence | HeldoutSequence, Field(discriminator="kind")]


class RenderConfig(_Strict):
    batch_size: int = Field(16, ge=1, description="frames rendered per read of the field")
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


class StudySetting(_Strict):
    """One point of the report's speed-against-error study: the run's fit with these changed."""

    kernels: int = Field(ge=1, description="K, the most kernels per pixel")
    split: Literal["energy", "exhaustive"] = "energy"
    tolerance: float = Field(0.0, ge=0, description="stop splitting at this relative residual")


class StudyConfig(_Strict):
    """The report's validation studies on a crop of the city (pipeline.study): held-out error
    against the number of training frames (paper Figure 7) and speed against error."""

    enabled: bool = True
    crop_px: int = Field(48, ge=1, description="edge of the centred square crop, city pixels "
                                               "(clipped to the image)")
    training_frames: tuple[Annotated[int, Field(ge=1)], ...] = Field(
        (25, 50, 75, 100, 150, 200), description="training-set sizes; sizes above the run's "
                                                 "training pairs are dropped, all of them are added")
    seed: int = Field(0, description="seed of the phase of the evenly spaced training subsets")
    settings: tuple[StudySetting, ...] = Field(
        (StudySetting(kernels=5), StudySetting(kernels=10), StudySetting(kernels=25),
         StudySetting(kernels=5, split="exhaustive"), StudySetting(kernels=10, split="exhaustive"),
         StudySetting(kernels=25, tolerance=0.02)),
        description="fit settings timed on all training pairs")


class ExportConfig(_Strict):
    fps: float = Field(12.0, gt=0, le=120)
    quality: int = Field(20, ge=0, le=51, description="H.264 CRF (lower = better)")
    tonemap: str = Field("filmic", description="tone-map operator (stages.tonemap.OPERATORS)")
    exposure: float | None = Field(None, gt=0, description="fixed exposure; None: from the sequence")
    report: bool = True
    study: StudyConfig = StudyConfig()

    @field_validator("tonemap")
    @classmethod
    def _known_operator(cls, value: str) -> str:
        if value not in OPERATORS:
            raise ValueError(f"unknown tone-map operator {value!r}; expected one of {sorted(OPERATORS)}")
        return value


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
    pairing: PairingConfig = PairingConfig()
    fit: FitConfig = Field(default_factory=FitConfig)
    render: RenderConfig = RenderConfig()
    export: ExportConfig = ExportConfig()
    ingest: IngestConfig = IngestConfig()
    demo: DemoConfig | None = None

    def camera_folder(self, camera: str) -> Path:
        """Absolute capture folder of ``camera`` ("sky" or "city")."""
        cam = getattr(self.cameras, camera)
        folder = cam.folder if cam.folder is not None else Path(camera)
        return folder if folder.is_absolute() else self.paths.inbox / folder

    def resolved(self) -> dict[str, Any]:
        """The config as plain JSON data (written into each run's record; durations in
        seconds, so ``Config.model_validate(config.resolved())`` gives the config back)."""
        return jsonable(self.model_dump(mode="python"))


def load_config(path: str | Path) -> Config:
    """Read, merge (``include:``), validate and resolve a config file.

    Raises
    ------
    ConfigError
        Missing/unreadable file, YAML syntax error, include cycle, or validation errors
        (one line per problem: key path, value, what was expected).
    """
    top = Path(path).resolve()
    data = _read_with_includes(top, ())
    try:
        config = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(top, exc)) from None
    config = _resolve_paths(config, top.parent)
    _check_input_files(top, config)
    return config


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``override`` on top of ``base``: mappings merge recursively, anything else replaces."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_with_includes(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    if path in chain:
        raise ConfigError(f"{chain[-1]}: include cycle: {' -> '.join(map(str, chain + (path,)))}")
    data = _read_yaml(path, chain[-1] if chain else None)
    includes = data.pop("include", None)
    if includes is None:
        return data
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError(f"{path}: include: expected a file name or a list of file names, "
                          f"got {includes!r}")
    merged: dict[str, Any] = {}
    for inc in includes:
        merged = deep_merge(merged, _read_with_includes((path.parent / inc).resolve(), chain + (path,)))
    return deep_merge(merged, data)


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a key given twice in one mapping (the last would win silently)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                hashable = hash(key) is not None
            except TypeError:
                hashable = False
            if hashable and key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"found duplicate key {key!r} (first at line {seen[key] + 1})", key_node.start_mark)
            if hashable:
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


#: Largest config file read, bytes.
_MAX_CONFIG_BYTES = 1 << 20


def _read_yaml(path: Path, included_from: Path | None) -> dict[str, Any]:
    where = f" (included from {included_from})" if included_from else ""
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path}: not a regular file{where}")
    try:
        raw = path.read_bytes()[: _MAX_CONFIG_BYTES + 1] if path.stat().st_size <= _MAX_CONFIG_BYTES \
            else None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file{where}: {exc.strerror}") from None
    if raw is None:
        raise ConfigError(f"{path}: config file over {_MAX_CONFIG_BYTES} bytes{where}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        bad = raw[exc.start:exc.start + 1]
        raise ConfigError(f"{path}: not UTF-8 text{where} (byte {exc.start}: {bad!r}); save the config "
                          "as UTF-8") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML{where}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: YAML nested too deeply{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, "
                          f"got {type(data).__name__}")
    return data


def _format_errors(path: Path, exc: ValidationError) -> str:
    lines = [f"{path}: {exc.error_count()} problem(s) in the config:"]
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"] if not _is_union_tag(p))
        if err["type"] == "extra_forbidden":
            allowed = _allowed_keys(err["loc"][:-1])
            hint = f"; expected one of: {', '.join(allowed)}" if allowed else ""
            lines.append(f"  {loc}: unknown key (value {_short(err['input'])}){hint}")
        elif err["type"] == "missing":
            lines.append(f"  {loc}: required key is missing")
        else:
            msg = err["msg"].removeprefix("Value error, ")
            # A stage dataclass names its own field ("ProbeGeometry.camera: ..."): append it.
            named = re.match(r"^[A-Z]\w*\.(\w+): (.*)$", msg, re.S)
            if named:
                loc, msg = f"{loc}.{named.group(1)}", named.group(2)
            lines.append(f"  {loc or '(top level)'}: {msg} (got {_short(err['input'])})")
    return "\n".join(lines)


def _is_union_tag(part: Any) -> bool:
    """pydantic puts union member names (e.g. 'SphereConfig', 'literal[...]', 'bars') in locations."""
    return isinstance(part, str) and (part[:1].isupper() or part.startswith(("literal[", "function-")))


def _allowed_keys(loc: tuple) -> list[str]:
    model: Any = Config
    for part in loc:
        if _is_union_tag(part) or isinstance(part, int):
            continue
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return []
        model = _model_in(field.annotation)
        if model is None:
            return []
    return sorted(getattr(model, "model_fields", {}))


def _model_in(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _model_in(arg)
        if found is not None:
            return found
    return None


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_input_files(top: Path, config: Config) -> None:
    """Files the config names as inputs must exist before any work starts (key path in the message)."""
    named: list[tuple[str, Path]] = [
        (f"cameras.{name}.response", getattr(config.cameras, name).response) for name in ("sky", "city")
        if isinstance(getattr(config.cameras, name).response, Path)]
    if config.probe.occlusion_mask is not None:
        named.append(("probe.occlusion_mask", config.probe.occlusion_mask))
    if config.fit.mask is not None:
        named.append(("fit.mask", config.fit.mask))
    named += [(f"render.sequences.{i}.map", Path(s.map)) for i, s in enumerate(config.render.sequences)
              if isinstance(s, RotationSequence) and s.map not in SHIPPED_MAPS]
    problems = [f"  {key}: no such file {path} (relative paths are resolved against {top.parent})"
                for key, path in named if not path.is_file()]
    problems += [f"  {key}: {problem}" for key, path in named if path.is_file()
                 for problem in [_unreadable(key, path)] if problem]
    for key in ("inbox", "work"):
        path = getattr(config.paths, key)
        if path.exists() and not path.is_dir():
            problems.append(f"  paths.{key}: {path} is a file, expected a folder")
    if problems:
        raise ConfigError("\n".join([f"{top}: {len(problems)} problem(s) in the config:", *problems]))


def _unreadable(key: str, path: Path) -> str | None:
    """Why a named input file cannot be used (opened now, before any work), or None."""
    from pipeline.captures import load_response
    from pipeline.imageio import read_info

    try:
        if key.endswith(".response"):
            load_response(path, key=key)
        else:
            read_info(path)
    except RelumeError as exc:
        return str(exc).removeprefix(f"{key}: ")
    except (OSError, ValueError) as exc:
        return f"cannot read {path} ({exc})"
    return None


def _resolve_paths(config: Config, base: Path) -> Config:
    def absolute(p: Path) -> Path:
        return p if p.is_absolute() else (base / p).resolve()

    paths = config.paths.model_copy(update={"inbox": absolute(config.paths.inbox),
                                            "work": absolute(config.paths.work)})
    cams = {}
    for name in ("sky", "city"):
        cam = getattr(config.cameras, name)
        update: dict[str, Any] = {}
        if isinstance(cam.response, Path):
            update["response"] = absolute(cam.response)
        if cam.capture is not None and cam.capture.output is not None:
            update["capture"] = cam.capture.model_copy(update={"output": absolute(cam.capture.output)})
        cams[name] = cam.model_copy(update=update)
    probe = config.probe
    if probe.occlusion_mask is not None:
        probe = probe.model_copy(update={"occlusion_mask": absolute(probe.occlusion_mask)})
    fit = config.fit
    if fit.mask is not None:
        fit = fit.model_copy(update={"mask": absolute(fit.mask)})
    sequences = tuple(
        s.model_copy(update={"map": str(absolute(Path(s.map)))})
        if isinstance(s, RotationSequence) and s.map not in SHIPPED_MAPS else s
        for s in config.render.sequences)
    return config.model_copy(update={
        "paths": paths, "cameras": config.cameras.model_copy(update=cams), "probe": probe, "fit": fit,
        "render": config.render.model_copy(update={"sequences": sequences})})
