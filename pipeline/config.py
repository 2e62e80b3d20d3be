"""Loading the site config: YAML -> validated :class:`~pipeline.schema.Config` (schema: :mod:`pipeline.schema`).

:func:`load_config` reads a YAML file, follows its ``include:`` (a file or a list,
relative to the including file; the included files are deep-merged first, the
including file's keys override: mappings merge key by key, lists and scalars are
replaced), renames deprecated keys (:data:`pipeline.schema.DEPRECATED_KEYS`, with a
warning naming the new key), drops removed ones (:data:`pipeline.schema.REMOVED_KEYS`,
with a warning saying why), validates the result against :class:`Config` and
resolves every relative path against **the folder of the config file named on the
command line** (not the CWD), so a crontab entry works from any directory.

Every error is a :class:`~pipeline.errors.ConfigError` whose lines name the key path
(``cameras.sky.timezone``), the value that arrived and what was expected, raised
before any work starts.
"""

from __future__ import annotations

import logging
import os
import re
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from pipeline.bounded import number_text
from pipeline.errors import ConfigError, display_text
from pipeline.schema import DEPRECATED_KEYS, REMOVED_KEYS, Config, RotationSequence
from pipeline.shipped import SHIPPED_MAPS
from stages.errors import RelumeError

__all__ = ["Config", "load_config", "deep_merge"]

log = logging.getLogger(__name__)


def load_config(path: str | Path) -> Config:
    """Read, merge (``include:``), validate and resolve a config file.

    Raises
    ------
    ConfigError
        Missing/unreadable file, YAML syntax error, include cycle, or validation errors
        (one line per problem: key path, value, what was expected).
    """
    top = _config_path(path)
    data = _removed_keys(top, _renamed_keys(top, _read_with_includes(top, ())))
    try:
        config = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(top, exc)) from None
    config = _resolve_paths(config, top.parent)
    _check_input_files(top, config)
    return config


def _config_path(path: str | Path) -> Path:
    """The config file's absolute path, symlinks resolved; ConfigError for a looping link or a
    name that is not UTF-8 (no log or catalog could name it)."""
    from pipeline.captures import is_utf8_name

    if not is_utf8_name(path):
        raise ConfigError(f"{display_text(path)}: the config file's name is not UTF-8 text; rename it")
    return _resolved(Path(path), "the config file")


def _resolved(path: Path, what: str) -> Path:
    """``path.resolve()``; ConfigError naming ``what`` for a symlink loop."""
    try:
        return path.resolve()
    except (OSError, RuntimeError):
        raise ConfigError(f"{path}: {what} is a symlink loop") from None


def _renamed_keys(top: Path, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with each deprecated key (:data:`~pipeline.schema.DEPRECATED_KEYS`) under its new
    name, and a warning naming the new key; both names at once is an error."""
    for (section, old), new in DEPRECATED_KEYS.items():
        node = data
        for part in section:
            node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict) or old not in node:
            continue
        where = ".".join(section)
        if new in node:
            raise ConfigError(f"{top}: {where}.{old} and {where}.{new} are the same setting; keep "
                              f"{where}.{new} only")
        log.warning("%s: %s.%s is deprecated; use %s.%s", top, where, old, where, new)
        node[new] = node.pop(old)
    return data


def _removed_keys(top: Path, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` without the keys that no longer exist (:data:`~pipeline.schema.REMOVED_KEYS`),
    each dropped with a warning saying why."""
    for (section, key), why in REMOVED_KEYS.items():
        node = data
        for part in section:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and key in node:
            log.warning("%s: %s.%s is no longer a setting and is ignored: %s", top,
                        ".".join(section), key, why)
            del node[key]
    return data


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
        merged = deep_merge(merged, _read_with_includes(_resolved(path.parent / inc, "an included file"),
                                                      chain + (path,)))
    return deep_merge(merged, data)


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a key given twice in one mapping (the last would win silently),
    aliases (``*name``: a few lines of them expand to billions of nodes) and number literals
    over :data:`pipeline.bounded.MAX_NUMBER_CHARS` characters."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            raise yaml.composer.ComposerError(
                None, None, "aliases (*name) are not allowed in a relume config; write the value "
                "out", self.peek_event().start_mark)
        return super().compose_node(parent, index)

    def construct_bounded_number(self, node):
        try:
            number_text(node.value)
        except ValueError as exc:
            raise yaml.constructor.ConstructorError(None, None, str(exc), node.start_mark) from None
        return (self.construct_yaml_int if node.tag.endswith(":int") else self.construct_yaml_float)(node)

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


for _tag in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float"):
    _UniqueKeyLoader.add_constructor(_tag, _UniqueKeyLoader.construct_bounded_number)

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
            # A stage dataclass names its own field ("ProbeGeometry.camera: ..." or
            # "search_s: ..."): append it to the key path.
            named = re.match(r"^(?:[A-Z]\w*\.)?(\w+): (.*)$", msg, re.S)
            value = err["input"]
            if named and named.group(1) in _allowed_keys(err["loc"]):
                loc, msg = f"{loc}.{named.group(1)}", named.group(2)
                value = value.get(named.group(1), value) if isinstance(value, dict) else value
            lines.append(f"  {loc or '(top level)'}: {msg} (got {_short(value)})")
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
    problems += [f"  {problem}" for problem in _folder_problems(config)]
    if problems:
        raise ConfigError("\n".join([f"{top}: {len(problems)} problem(s) in the config:", *problems]))


def _folder_problems(config: Config) -> list[str]:
    """What is wrong with the config's folders: the work folder must not be a file nor in the
    inbox (relume would write among the captures, which are only ever read), and every camera
    folder must be inside the inbox (a ``..`` folder would catalogue other files)."""
    inbox, work = _resolved(config.paths.inbox, "paths.inbox"), _resolved(config.paths.work, "paths.work")
    problems = [f"paths.{key}: {path} is not a folder (a file, or a link to one)"
                for key, path in (("inbox", config.paths.inbox), ("work", config.paths.work))
                if os.path.lexists(path) and not path.is_dir()]
    if work == inbox or inbox in work.parents:
        problems.append(f"paths.work: {config.paths.work} is inside paths.inbox {config.paths.inbox}; "
                        "relume would write into the inbox: put the work folder beside it")
    for camera in ("sky", "city"):
        folder = _resolved(config.camera_folder(camera), f"cameras.{camera}.folder")
        if folder != inbox and inbox not in folder.parents:
            problems.append(f"cameras.{camera}.folder: {config.camera_folder(camera)} leads to "
                            f"{folder}, outside paths.inbox {inbox}; a camera folder must be inside "
                            "the inbox")
    return problems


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
        return p if p.is_absolute() else _resolved(base / p, "a path in the config")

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
