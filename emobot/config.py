"""Configuration: ``config.toml`` -> typed models, with environment overrides.

Layout (every section the design names)::

    seed = 7                     # the run's master seed
    [clock]        mode = "virtual" | "real"
    [recording]    dir, enabled, raw_frames, transitions_csv
    [runtime]      shutdown and restart timings
    [drivers.NAME] one driver each; ``plugin = "..."`` picks the entry point (default NAME)
    [interpreters.NAME]  one handler each (eda_arousal, facial_emotion, board_state, ...)
    [session] [policy] [game]   the handlers of those names
    [mqtt]         the MQTT bridge driver

Every plugin section may say ``enabled = false``. Plugin sections are validated by the plugin's
own ``Config`` model (``emobot.plugin.validate_config``) before any task starts.

Environment overrides: ``EMOBOT__SECTION__KEY=value`` (double underscores separate the key
path; the value is read as a TOML value when it parses as one, else as a string), e.g.
``EMOBOT__DRIVERS__SIM__SUBJECTS=3`` or ``EMOBOT__CLOCK__MODE=real``.

Errors name the file, the key path (and its line when it can be found) and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from emobot.errors import ConfigError

ENV_PREFIX = "EMOBOT__"
#: a config file is a page of TOML; anything this large is the wrong file
MAX_CONFIG_BYTES = 4 << 20

def _plain(annotation: Any) -> set[Any]:
    """The types an annotation allows (``float | None`` -> {float, NoneType})."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return {a for arg in args for a in _plain(arg)}
    if typing.get_origin(annotation) is typing.Annotated:
        return _plain(args[0])
    return {annotation}


class TomlModel(BaseModel):
    """Base of every configuration model: values are what TOML says, not what pydantic can coax.

    Pydantic's lax mode reads ``"no"`` as ``False`` and ``true`` as ``1.0``, and accepts
    ``inf``/``nan``; a config file that says ``enabled = "no"`` or ``session_budget_s = true``
    is a mistake to report, not to guess at. So: a ``bool`` field takes only ``true``/``false``;
    a number field refuses booleans; floats must be finite.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _toml_types(cls, value: Any, info: ValidationInfo) -> Any:
        fld = cls.model_fields.get(info.field_name or "")
        if fld is None:
            return value
        allowed = _plain(fld.annotation)
        if (bool in allowed and not isinstance(value, bool) and not allowed & {int, float, str}
                and (value is not None or type(None) not in allowed)):
                raise ValueError(f"must be true or false, not {value!r:.40}")
        if isinstance(value, bool) and bool not in allowed and allowed & {int, float}:
            raise ValueError(f"must be a number, not {str(value).lower()}")
        return value


_Section = TomlModel.model_config


class ClockConfig(TomlModel):
    mode: Literal["virtual", "real"] = "virtual"


class RecordingConfig(TomlModel):
    enabled: bool = True
    dir: Path = Path("recordings")
    #: store camera pixels (PNG, base64) in the JSONL — off by default for privacy
    raw_frames: bool = False
    #: also write ``transitions.csv`` (one row per Transition) next to the recordings
    transitions_csv: bool = True
    #: "gzip": write ``*.jsonl.gz`` (about 8x smaller; sync-flushed every 64 KiB / 0.25 s, so a
    #: crash loses at most that much); "none": plain ``*.jsonl`` flushed per line
    compress: Literal["none", "gzip"] = "none"
    #: event kinds not written (high-rate streams one may not want on disk)
    exclude_kinds: tuple[str, ...] = ()


class RuntimeConfig(TomlModel):
    shutdown_timeout_s: float = Field(default=5.0, gt=0, le=600)
    restart_initial_s: float = Field(default=0.5, gt=0, le=3600)
    restart_max_s: float = Field(default=30.0, gt=0, le=86400)
    #: a driver failing this many times in a row is given up (0 = never)
    restart_limit: int = Field(default=0, ge=0, le=1_000_000)
    #: after giving a component up: keep the rest running, or stop the daemon cleanly
    on_give_up: Literal["continue", "stop"] = "continue"
    watchdog_s: float = Field(default=10.0, gt=0, le=3600)
    #: a ``bus_stats`` event (queue depths, drops) every this many clock seconds; 0 = never
    bus_stats_s: float = Field(default=10.0, ge=0, le=3600)
    #: stop once every driver has returned (how the simulator ends a study)
    exit_when_drivers_done: bool = True


class StateConfig(TomlModel):
    #: what the policy observes at a decision point: ``onehot`` (the paper's 8-slot one-hot of
    #: the state) or ``belief`` (the affect filter's belief, emobot.belief.observation); a
    #: learned policy must have been trained on the same encoding (its sidecar says which)
    encoding: Literal["onehot", "belief"] = "onehot"


class Settings(TomlModel):
    """The whole configuration file. Plugin sections stay raw until their plugin validates them."""

    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    clock: ClockConfig = ClockConfig()
    recording: RecordingConfig = RecordingConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    state: StateConfig = StateConfig()
    drivers: dict[str, dict[str, Any]] = Field(default_factory=dict)
    interpreters: dict[str, dict[str, Any]] = Field(default_factory=dict)
    session: dict[str, Any] | None = None
    policy: dict[str, Any] | None = None
    game: dict[str, Any] | None = None
    mqtt: dict[str, Any] | None = None
    #: Lab Streaming Layer outlets (``plugins.lsl_outlet``); absent: none
    lsl: dict[str, Any] | None = None
    #: the operator console (``plugins.console``); absent: none
    console: dict[str, Any] | None = None


@dataclass(frozen=True)
class ComponentSpec:
    """One configured plugin: where it was configured and what it is."""

    group: Literal["emobot.drivers", "emobot.handlers"]
    name: str  # the instance name, e.g. "head_camera"
    plugin: str  # the entry-point name, e.g. "camera"
    where: str  # the key path of its section, e.g. "drivers.head_camera"
    raw: dict[str, Any]


@dataclass(frozen=True)
class LoadedConfig:
    settings: Settings
    path: Path | None
    raw: dict[str, Any]
    text: str
    file: str = ""
    #: key paths set from outside the file -> where they came from ("environment EMOBOT__X",
    #: "option --policy"), so that errors blame the variable or option instead of a file line
    sources: Mapping[str, str] = field(default_factory=dict)

    @property
    def behaviour(self) -> dict[str, Any]:
        """The effective configuration minus where outputs go (which changes no decision)."""
        data: dict[str, Any] = json.loads(json.dumps(self.raw, default=str))
        rec = data.get("recording")
        if isinstance(rec, dict):
            rec.pop("dir", None)
        return data

    @property
    def digest(self) -> str:
        """sha256 of :attr:`behaviour`, for recording headers."""
        blob = json.dumps(self.behaviour, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()

    def components(self) -> list[ComponentSpec]:
        """Every enabled plugin section, drivers first, in file order."""
        specs: list[ComponentSpec] = []
        s = self.settings
        for name, raw in s.drivers.items():
            specs.append(_spec("emobot.drivers", name, raw, f"drivers.{name}"))
        if s.mqtt is not None:
            specs.append(_spec("emobot.drivers", "mqtt", s.mqtt, "mqtt"))
        for name, raw in s.interpreters.items():
            specs.append(_spec("emobot.handlers", name, raw, f"interpreters.{name}"))
        for name in ("session", "policy", "game", "lsl", "console"):
            raw = getattr(s, name)
            if raw is not None:
                specs.append(_spec("emobot.handlers", name, raw, name))
        for sp in specs:
            enabled = sp.raw.get("enabled", True)
            if not isinstance(enabled, bool):
                raise ConfigError(where(self.file, self.text, f"{sp.where}.enabled", self.sources)
                                  + f"must be true or false (got {enabled!r})")
        return [sp for sp in specs if sp.raw.get("enabled", True)]

    def locate(self, key_path: str) -> int | None:
        """Best-effort line number of ``key_path`` in the file text."""
        return locate_key(self.text, key_path)


def _spec(group: Any, name: str, raw: dict[str, Any], where: str) -> ComponentSpec:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: must be a table, got {type(raw).__name__}")
    raw = dict(raw)
    plugin = raw.pop("plugin", name)
    if not isinstance(plugin, str):
        raise ConfigError(f"{where}.plugin: must be a string, got {plugin!r}")
    return ComponentSpec(group, name, plugin, where, raw)


def locate_key(text: str, key_path: str) -> int | None:
    """Line (1-based) where the last key of ``key_path`` is set, searching within its table."""
    if not text:
        return None
    parts = [p for p in key_path.split(".") if p]
    if not parts:
        return None
    lines = text.splitlines()

    def header_line(table: list[str]) -> int | None:
        pat = re.compile(
            r"^\s*\[\s*" + r"\s*\.\s*".join(map(re.escape, table)) + r"\s*\]\s*(#.*)?$"
        )
        return next((i for i, ln in enumerate(lines) if pat.match(ln)), None)

    whole = header_line(parts)
    if whole is not None:
        return whole + 1
    # Try the longest table prefix that appears as a [header].
    for cut in range(len(parts) - 1, -1, -1):
        table, rest = parts[:cut], parts[cut:]
        start = 0
        if table:
            found = header_line(table)
            if found is None:
                continue
            start = found + 1
        key = re.compile(r"^\s*" + re.escape(rest[0]) + r"\s*=")
        for i in range(start, len(lines)):
            if lines[i].lstrip().startswith("[") and i > start - 1 and table:
                break
            if key.match(lines[i]):
                return i + 1
        if table:
            return start  # the header line of the table
    return None


def source_of(key_path: str, sources: Mapping[str, str] | None) -> str | None:
    """Where ``key_path`` (or the table holding it) was set from outside the file, if it was."""
    if not sources:
        return None
    parts = key_path.split(".")
    for cut in range(len(parts), 0, -1):
        origin = sources.get(".".join(parts[:cut]))
        if origin is not None:
            return origin
    return None


def where(file: str, text: str, key_path: str, sources: Mapping[str, str] | None = None) -> str:
    """``"file:line: key.path: "`` or ``"environment EMOBOT__A__B: key.path: "``."""
    origin = source_of(key_path, sources)
    if origin is None:
        line = locate_key(text, key_path) if text else None
        origin = f"{file}:{line}" if file and line else file
    return f"{origin + ': ' if origin else ''}{key_path}: "


def format_validation_error(
    err: ValidationError,
    *,
    prefix: str = "",
    file: str = "",
    text: str = "",
    sources: Mapping[str, str] | None = None,
) -> str:
    """One line per problem: ``file:line: key.path: message (got value)``.

    A key set by an environment variable or a command-line option (``sources``) names that
    variable or option instead of a line of the file.
    """
    out = []
    for e in err.errors():
        path = ".".join(str(p) for p in (prefix.split(".") if prefix else []) + list(e["loc"]))
        got = "" if e["type"] == "missing" else f" (got {_short(e.get('input'))})"
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        else:
            msg = e["msg"]
        out.append(f"{where(file, text, path, sources)}{msg}{got}")
    return "\n".join(out)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _parse_env_value(value: str) -> Any:
    try:
        return tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return value


def apply_env_overrides(raw: dict[str, Any], environ: Mapping[str, str],
                        sources: dict[str, str] | None = None) -> dict[str, Any]:
    """A copy of ``raw`` with every ``EMOBOT__A__B=value`` applied as ``raw[a][b] = value``.

    ``sources``, when given, receives ``"a.b" -> "environment EMOBOT__A__B"`` for each.
    """
    out = json.loads(json.dumps(raw, default=str)) if raw else {}
    for name, value in sorted(environ.items()):
        if not name.startswith(ENV_PREFIX):
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__") if p]
        if not path:
            continue
        node = out
        for i, part in enumerate(path[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"environment {name}: {'.'.join(path[: i + 1])} is not a table "
                                  "in the config")
            node = nxt
        node[path[-1]] = _parse_env_value(value)
        if sources is not None:
            sources[".".join(path)] = f"environment {name}"
    return out


def set_key(raw: dict[str, Any], key_path: str, value: Any) -> None:
    """Set ``a.b.c = value`` in a raw config dict (used for CLI overrides)."""
    parts = key_path.split(".")
    node = raw
    for i, part in enumerate(parts[:-1]):
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{'.'.join(parts[: i + 1])}: must be a table to set {key_path}")
    node[parts[-1]] = value


def parse(text: str, *, file: str = "<config>", environ: Mapping[str, str] | None = None,
          overrides: Mapping[str, Any] | None = None, path: Path | None = None,
          override_sources: Mapping[str, str] | None = None) -> LoadedConfig:
    """Parse TOML text into a :class:`LoadedConfig`.

    ``override_sources`` names where each override came from (``{"policy.policy": "option
    --policy"}``); by default an override is "the command line".

    Raises:
        ConfigError: TOML syntax or a value the models refuse; the message names file, line, key
            (or the environment variable / option that set the key).
    """
    text = text.removeprefix("\ufeff")  # a UTF-8 BOM (Windows editors write one)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{file}: invalid TOML: {err}") from None
    except RecursionError:  # tomllib recurses on nested arrays: "a = " + "[" * 3000
        raise ConfigError(f"{file}: invalid TOML: arrays or tables nested too deeply") from None
    sources: dict[str, str] = {}
    raw = apply_env_overrides(raw, os.environ if environ is None else environ, sources)
    for key, value in (overrides or {}).items():
        set_key(raw, key, value)
        sources[key] = (override_sources or {}).get(key, "the command line")
    try:
        settings = Settings.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(
            format_validation_error(err, file=file, text=text, sources=sources)
        ) from None
    return LoadedConfig(
        settings=settings, path=path, raw=raw, text=text, file=file, sources=sources
    )


def from_mapping(raw: Mapping[str, Any], *, file: str = "<config>") -> LoadedConfig:
    """A :class:`LoadedConfig` from an already-parsed mapping (e.g. a recording's header)."""
    data = json.loads(json.dumps(dict(raw), default=str))
    try:
        settings = Settings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, file=file)) from None
    return LoadedConfig(settings=settings, path=None, raw=data, text="", file=file)


def load(path: str | os.PathLike[str], *, environ: Mapping[str, str] | None = None,
         overrides: Mapping[str, Any] | None = None,
         override_sources: Mapping[str, str] | None = None) -> LoadedConfig:
    """Read and validate a config file (see :func:`parse`)."""
    p = Path(path)
    try:
        if p.is_dir():
            raise ConfigError(f"{p}: is a directory, not a config file")
        with p.open("rb") as f:  # bounded: --config /dev/zero must not read forever
            data = f.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read config file: {err.strerror or err}") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: config file larger than {MAX_CONFIG_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ConfigError(f"{p}:{line}: config file is not UTF-8 text "
                          f"(byte 0x{data[err.start]:02x} at offset {err.start})") from None
    return parse(text, file=str(p), environ=environ, overrides=overrides, path=p,
                 override_sources=override_sources)
