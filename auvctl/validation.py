"""Reading TOML files into validated pydantic models, with errors that name file and key."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, PositiveFloat, ValidationError

from auvctl.errors import InputError, Problem

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base of every settings model: unknown keys are errors, NaN and inf are rejected, and
    types are strict (TOML has types: ``"0.1"`` is not a number, ``"yes"`` not a boolean,
    ``5.0`` not a count; an integer is still accepted where a real number is expected)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)


#: fixed-length vectors of the settings files (positions, poses, per-DoF values)
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[float], Field(min_length=6, max_length=6)]
PositiveVec3 = Annotated[list[PositiveFloat], Field(min_length=3, max_length=3)]
PositiveVec6 = Annotated[list[PositiveFloat], Field(min_length=6, max_length=6)]
NonNegativeVec6 = Annotated[list[NonNegativeFloat], Field(min_length=6, max_length=6)]


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning a missing file or a syntax error into an `InputError`.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(str(path), [Problem("", "file not found")]) from None
    except IsADirectoryError:
        raise InputError(str(path), [Problem("", "is a folder, not a TOML file")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(path), [Problem("", f"cannot be read: {exc}")]) from None
    return parse_toml(text, str(path))


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML text; a syntax error is reported with its line and column.

    Parameters
    ----------
    text : str
    source : str
        Name of the file the text came from, for messages.

    Returns
    -------
    dict
    """
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        where = f"line {m.group(1)}, column {m.group(2)}: " if m else ""
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
        raise InputError(source, [Problem("", f"TOML syntax error at {where}{reason}")]) from None


class KeyedValueError(ValueError):
    """A model validator's error that belongs to one key of the model, not to the whole
    table (e.g. a mass matrix that is not positive definite because of ``rigid_body``).

    Parameters
    ----------
    key : str
        Dotted key relative to the validated model.
    message : str
    """

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


def _loc_to_key(loc: tuple[Any, ...]) -> str:
    key = ""
    for part in loc:
        if isinstance(part, int):
            key += f"[{part}]"
        elif part in ("function-after", "function-before", "function-wrap"):
            continue
        else:
            key += ("." if key else "") + str(part)
    return key


def _input_loc(loc: tuple[Any, ...], data: Any, missing: bool) -> tuple[Any, ...]:
    """The parts of a pydantic error location that are keys of the input ``data``.

    Pydantic puts the member of a union it tried into the location (``float``,
    ``list[float]``, the discriminator value ``spiral``); those are not keys of the file.
    Walking the input tells them apart: a key is present in its table, except the last
    part of a ``missing`` error.
    """
    out: list[Any] = []
    node = data
    for i, part in enumerate(loc):
        if isinstance(part, int):
            out.append(part)
            node = node[part] if isinstance(node, list) and -len(node) <= part < len(node) else None
        elif isinstance(node, dict) and part in node:
            out.append(part)
            node = node[part]
        elif isinstance(node, dict) and missing and i == len(loc) - 1:
            out.append(part)
    return tuple(out)


def problems_from(exc: ValidationError, prefix: str = "", data: Any = None) -> list[Problem]:
    """Turn a pydantic error into one `Problem` per failing key.

    Parameters
    ----------
    exc : pydantic.ValidationError
    prefix : str
        Dotted path the validated object lives at.
    data : dict, optional
        The validated input; when given, union-member tags are dropped from the keys and the
        errors of the members of one union are merged into one problem.

    Returns
    -------
    list of Problem
    """
    messages: dict[str, list[str]] = {}
    for err in exc.errors(include_url=False):
        if data is None:
            loc = tuple(
                p for p in err["loc"] if not (isinstance(p, str) and "[" in p and "]" in p)
            )
        else:
            loc = _input_loc(err["loc"], data, err["type"] == "missing")
        key = _loc_to_key(loc)
        cause = err.get("ctx", {}).get("error")
        if isinstance(cause, KeyedValueError):
            key = f"{key}.{cause.key}" if key else cause.key
        if prefix:
            key = f"{prefix}.{key}" if key else prefix
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        elif err["type"] == "missing":
            msg = "required key is missing"
        msg = msg.removeprefix("Value error, ")
        seen = messages.setdefault(key, [])
        if msg not in seen:
            seen.append(msg)
    # several errors at one key come from the members of a union: any one would do
    return [Problem(key, "; or ".join(msgs)) for key, msgs in messages.items()]


def validate(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate ``data`` against ``model``; every problem is reported at once.

    Parameters
    ----------
    model : pydantic model class
    data : dict
    source : str
        File name for messages.

    Returns
    -------
    instance of ``model``

    Raises
    ------
    InputError
        With every problem and its dotted key path.
    """
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise InputError(source, problems_from(exc, data=data)) from None
