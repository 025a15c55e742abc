"""Load a scenario: TOML file (or a shipped scenario by name) + `--set key.path=value`
overrides -> a validated `Scenario`, or one `ScenarioError` that lists every problem as
`FILE: field.path: what is wrong`.

Paths inside a scenario (a map raster, LiteSAM weights) are relative to the scenario file;
the loader resolves them and checks they exist, so a missing map is a schema error naming
`map.name`, not a crash minutes into a run.
"""

from __future__ import annotations

import tomllib
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from orthonav.nav.errors import ConfigError
from orthonav.nav.maps import shipped_maps
from orthonav.scenarios.schema import Scenario

ModelT = typing.TypeVar("ModelT", bound=BaseModel)
LIBRARY = Path(__file__).resolve().parent  # the shipped scenario library (scenarios/*.toml)


class ScenarioError(ConfigError):
    """A scenario that cannot be used; `problems` holds one `field.path: message` per error."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source, self.problems = source, problems
        super().__init__("\n".join(f"{source}: {p}" for p in problems))


def library() -> list[str]:
    """Names of the shipped scenarios (`orthonav run NAME` finds them)."""
    return sorted(p.stem for p in LIBRARY.glob("*.toml"))


def scenario_path(name_or_path: str | Path) -> Path:
    """A scenario file path, or the shipped scenario of that name."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == "" and (LIBRARY / f"{p.name}.toml").is_file() and len(p.parts) == 1:
        return LIBRARY / f"{p.name}.toml"
    raise ScenarioError(str(p), [f"no such scenario file (shipped scenarios: {', '.join(library())})"])


def load_scenario(name_or_path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Read, override and validate a scenario file (see the module docstring)."""
    path = scenario_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), [f"TOML syntax error: {exc}"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), [f"cannot read: {exc}"]) from None
    return scenario_from_dict(data, source=str(path), base_dir=path.parent, overrides=overrides)


def scenario_from_dict(data: dict, *, source: str = "<scenario>", base_dir: str | Path | None = None,
                       overrides: Sequence[str] = ()) -> Scenario:
    """Validate scenario data (a parsed TOML document, or `Scenario.as_run()` from a recording)."""
    scenario = validate_tables(Scenario, data, source=source, overrides=overrides)
    return _resolve_paths(scenario, Path(base_dir) if base_dir is not None else Path.cwd(), source)


def validate_tables(model: type[ModelT], data: dict, *, source: str, overrides: Sequence[str] = ()) -> ModelT:
    """`data` with `overrides` applied, validated as `model` (a scenario, or another settings
    table such as a log replay's); ScenarioError naming `source` and each bad key."""
    if not isinstance(data, dict):
        raise ScenarioError(source, [f"expected a table of {model.__name__} sections, got {type(data).__name__}"])
    data, origin = apply_overrides(data, overrides, source)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(source, [_describe(e, origin) for e in exc.errors()]) from None


# -- overrides --------------------------------------------------------------------------------------
def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], value). The value is read as a TOML value (numbers,
    booleans, arrays, inline tables, quoted strings, `inf`); anything else is a plain string."""
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key.path=value")
    key, raw = (part.strip() for part in text.split("=", 1))
    path = key.split(".")
    if not key or any(not part for part in path):
        raise ConfigError(f"--set {text!r}: expected a dotted key like estimator.name, got {key!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


def apply_overrides(data: dict, overrides: Sequence[str], source: str = "<scenario>") -> tuple[dict, dict[str, str]]:
    """A copy of `data` with each override applied, and which dotted paths they set (so errors
    on them can say so)."""
    out = _deep_copy(data)
    origin: dict[str, str] = {}
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for i, part in enumerate(path[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ScenarioError(source, [f"{'.'.join(path[:i + 1])}: is a value, not a table (--set {text})"])
            node = child
        node[path[-1]] = value
        origin[".".join(path)] = text
    return out, origin


def _deep_copy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d


# -- error messages ---------------------------------------------------------------------------------
def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through Optional, unions, lists, Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _branch(models: list[type[BaseModel]], tag: str) -> type[BaseModel] | None:
    """The union member an error-path tag names (a class name or a `kind` literal)."""
    for m in models:
        kind = m.model_fields.get("kind")
        if m.__name__ == tag or (kind is not None and tag in typing.get_args(kind.annotation)):
            return m
    return None


def _walk(loc: tuple) -> tuple[list[str], type[BaseModel] | None]:
    """The user-facing path of a pydantic error location (union branch tags dropped, list
    indices as [i]) and the model at its end (None past a plain value)."""
    parts: list[str] = []
    model: type[BaseModel] | None = Scenario
    last: list[type[BaseModel]] = []  # the models the previous field can hold
    for item in loc:
        if isinstance(item, int):
            if parts:
                parts[-1] += f"[{item}]"
            continue
        name = str(item)
        if last and (model is None or name not in model.model_fields):
            chosen = _branch(last, name)
            if chosen is not None or name == "str":  # a union branch tag, not a key
                model, last = chosen, []
                continue
        parts.append(name)
        field = model.model_fields.get(name) if model is not None else None
        last = _models_in(field.annotation) if field is not None else []
        model = last[0] if len(last) == 1 else None
    return parts, model


def _describe(error: dict, origin: dict[str, str]) -> str:
    loc = tuple(error["loc"])
    parts, model = _walk(loc)
    kind, msg = error["type"], error["msg"]
    if kind == "extra_forbidden":
        _, parent = _walk(loc[:-1])
        valid = sorted(parent.model_fields) if parent is not None else []
        msg = f"unknown key {loc[-1]!r}" + (f" (expected one of: {', '.join(valid)})" if valid else "")
    elif kind == "missing":
        msg = "required but missing"
    else:
        msg = msg.removeprefix("Value error, ")
        # A component's own check names the field it failed on: put it on the path.
        head, sep, rest = msg.partition(": ")
        if sep and model is not None and head.split(".")[0].split("[")[0] in model.model_fields:
            parts, msg = parts + head.split("."), rest
        if kind not in ("value_error", "effects_value", "union_tag_invalid") and "input" in error:
            msg += f" (got {error['input']!r})"
    path = ".".join(parts) if parts else "(top level)"
    hint = next((f" (set by --set {text})" for key, text in origin.items()
                 if path == key or path.startswith(key + ".") or path.startswith(key + "[")), "")
    return f"{path}: {msg}{hint}"


# -- paths ------------------------------------------------------------------------------------------
def _resolve_raster(value: str, field: str, base: Path, source: str) -> str:
    if value in shipped_maps():
        return value
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if not p.is_file():
        raise ScenarioError(source, [f"{field}: {value!r} is neither a shipped map ({', '.join(shipped_maps())}) nor "
                                     f"a file (looked for {p})"])
    return str(p.resolve())


def _resolve_paths(scenario: Scenario, base: Path, source: str) -> Scenario:
    m = scenario.map
    update = {"name": _resolve_raster(m.name, "map.name", base, source)}
    if m.render is not None:
        update["render"] = _resolve_raster(m.render, "map.render", base, source)
    scenario = scenario.model_copy(update={"map": m.model_copy(update=update)})
    mt = scenario.matcher
    if mt.name == "litesam" and mt.weights not in (None, "random"):
        p = Path(mt.weights).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            raise ScenarioError(source, [f"matcher.weights: no weights file {mt.weights!r} (looked for {p})"])
        scenario = scenario.model_copy(update={"matcher": mt.model_copy(update={"weights": str(p.resolve())})})
    elif mt.name == "litesam" and mt.weights is None:
        from orthonav.matcher.litesam.inference import DEFAULT_WEIGHTS  # torch: only for LiteSAM scenarios

        if not DEFAULT_WEIGHTS.is_file():
            raise ScenarioError(source, [f"matcher.weights: LiteSAM's shipped weights are not there ({DEFAULT_WEIGHTS}); "
                                         "train them (orthonav train-matcher) or set weights to a file or 'random'"])
    return scenario
