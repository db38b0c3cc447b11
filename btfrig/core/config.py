"""Loading and validating TOML configuration files.

Every config file (rig, scene, schedule) is a pydantic model. :func:`load_config` reads a TOML file
and validates it; any problem raises :class:`ConfigError` whose message names the file, the field
(as a dotted path, e.g. ``camera.resolution[1]``) and what was expected, before anything runs.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from btfrig.core.errors import InputError

M = TypeVar("M", bound=BaseModel)


class ConfigError(InputError):
    """An invalid or unreadable config file. ``str()`` is a message for the operator."""

    def __init__(self, path: Path | str, problems: list[str]):
        self.path = Path(path)
        self.problems = problems
        super().__init__(f"{self.path}: invalid config\n" + "\n".join(f"  - {p}" for p in problems))


class StrictModel(BaseModel):
    """Base for config sections: unknown keys are errors (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def _field_path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def format_validation_error(exc: ValidationError) -> list[str]:
    problems = []
    for err in exc.errors():
        where = _field_path(tuple(err.get("loc", ())))
        msg = err.get("msg", "invalid")
        got = err.get("input")
        if err.get("type") == "missing":
            problems.append(f"{where}: required field is missing")
        elif err.get("type") == "extra_forbidden":
            problems.append(f"{where}: unknown field (check the spelling)")
        else:
            problems.append(f"{where}: {msg} (got {got!r})")
    return problems


def validate_config(data: dict, model: type[M], path: Path | str = "<config>") -> M:
    """Validate an already-parsed mapping against ``model``; raise :class:`ConfigError`."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(path, format_validation_error(exc)) from None


def load_config(path: Path | str, model: type[M]) -> M:
    """Read a TOML file and validate it against ``model``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(path, [f"cannot read file: {exc.strerror or exc}"]) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(path, [f"not UTF-8 text (byte {exc.start})"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, [f"TOML syntax error: {exc}"]) from None
    return validate_config(data, model, path)
