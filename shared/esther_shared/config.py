"""Settings files: YAML or JSON, validated by a service's pydantic model, overridable from the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

S = TypeVar("S", bound=BaseModel)


class ConfigError(ValueError):
    """A settings file or override that cannot be used; names the file and the field."""

    def __init__(self, source: str, field: str, reason: str) -> None:
        super().__init__(f"{source}: {field}: {reason}")
        self.source = source
        self.field = field
        self.reason = reason


def read_mapping(path: Path) -> dict[str, Any]:
    """Read a YAML or JSON mapping from ``path``; ConfigError if missing, unreadable or not a mapping."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(str(path), "<file>", "no such file") from None
    except OSError as exc:
        raise ConfigError(str(path), "<file>", exc.strerror or str(exc)) from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), "<file>", "not UTF-8 text") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        kind = "JSON" if path.suffix == ".json" else "YAML"
        raise ConfigError(str(path), "<file>", f"not valid {kind}: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(str(path), "<file>", "must hold a mapping of settings")
    return data


def apply_override(data: dict[str, Any], assignment: str) -> None:
    """Apply ``a.b.c=value`` (value parsed as YAML: numbers, booleans, lists) to nested ``data``."""
    if "=" not in assignment:
        raise ConfigError("--set", assignment, "expected KEY=VALUE")
    dotted, raw = assignment.split("=", 1)
    parts = [p for p in dotted.strip().split(".") if p]
    if not parts:
        raise ConfigError("--set", assignment, "empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError("--set", dotted, f"value is not valid YAML: {exc}") from None
    node = data
    for p in parts[:-1]:
        nxt = node.get(p)
        if not isinstance(nxt, dict):
            nxt = node[p] = {}
        node = nxt
    node[parts[-1]] = value


def validate(model: type[S], data: dict[str, Any], source: str) -> S:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<settings>"
        raise ConfigError(source, loc, err.get("msg", "invalid")) from None


def load_settings(model: type[S], path: Path | str | None = None, overrides: list[str] | None = None) -> S:
    data = read_mapping(Path(path)) if path is not None else {}
    for o in overrides or []:
        apply_override(data, o)
    source = str(path) if path is not None else "settings"
    if overrides:
        source += " (with --set overrides)"
    return validate(model, data, source)
