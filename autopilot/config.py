"""Checking TOML documents (profiles, scenarios, campaigns) against a declared schema.

Every message names the file, the dotted key, the value found and what was expected, so a
user can fix the file from the one line the command prints.
"""

from __future__ import annotations

import copy
import math
import os
import json
import re
import threading
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from autopilot.errors import ConfigError
from autopilot.files import FileTooLarge, NotARegularFile, read_file

#: The largest TOML document read (scenarios, profiles, campaigns and overlays are a few KB):
#: a file of gigabytes named by mistake is refused before it is read, not parsed for minutes.
TOML_MAX_BYTES = 16 * 1024 * 1024

__all__ = ["Field", "Table", "load_toml", "check_table", "fail", "scenario_toml", "is_file"]


@dataclass(frozen=True)
class Field:
    """One scalar (or list of scalars) key of a table.

    kind is float, int, str, bool or list; for lists, item is the item kind and length the
    required length (None for any). lo and hi bound numbers (inclusive); choices bounds strings.
    """

    kind: type
    required: bool = True
    default: Any = None
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    item: type | None = None
    length: int | None = None
    positive: bool = False
    doc: str = ""


@dataclass(frozen=True)
class Table:
    """A sub-table: fields by key, plus nested tables; open=True admits any key (checked later)."""

    fields: Mapping[str, "Field | Table"]
    required: bool = True
    open: bool = False


def native_loop_enabled() -> bool:
    """The environment's ``AUTOPILOT_NATIVE``: 1 (unset: the default) flies runs in the
    compiled frame loop (`autopilot.plant.native`), 0 through JSBSim's Python API; anything
    else is a ConfigError. Read by the command line before anything is flown."""
    switch = os.environ.get("AUTOPILOT_NATIVE", "1")
    if switch not in ("0", "1"):
        raise ConfigError(f"environment AUTOPILOT_NATIVE = {switch!r}: expected 1 (the compiled "
                          "frame loop, the default) or 0 (JSBSim's Python API)")
    return switch == "1"


def is_file(path: str | Path) -> bool:
    """Path.is_file that says False, not OSError or ValueError, for a name the OS refuses
    (too long, a NUL byte)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def fail(source: str, key: str, value: Any, expected: str) -> ConfigError:
    """The package's one-line configuration error."""
    return ConfigError(f"{source}: {key} = {value!r}: expected {expected}")


MAX_DEPTH = 32
"""Deepest nesting of tables and arrays a document may have (the shipped ones use 4)."""


def _depth(value: Any, level: int = 0) -> int:
    if level > MAX_DEPTH:
        return level
    if isinstance(value, Mapping):
        return max((_depth(v, level + 1) for v in value.values()), default=level + 1)
    if isinstance(value, list):
        return max((_depth(v, level + 1) for v in value), default=level + 1)
    return level


def check_input_file(flag: str, path: str | Path) -> Path:
    """``path`` as given for ``flag`` (e.g. --gains), refused in one line unless it is a file."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag} {path}: is a folder; expected a TOML file")
    if not p.is_file():
        raise ConfigError(f"{flag} {path}: " + ("is not a regular file (a FIFO, socket or device); "
                                                "expected a TOML file" if p.exists()
                                                else "no such file"))
    return p


#: Documents parsed by `load_toml(..., remember=True)`, by their text: a campaign worker's
#: runs read the same profile each time, and parsing it costs several times what validating
#: and building the profile does. The same text always parses to the same document.
_PARSED: dict[str, dict[str, Any]] = {}
_PARSED_MAX = 16
_PARSED_LOCK = threading.Lock()     # a worker's threads may load profiles at once


def load_toml(path: str | Path, *, remember: bool = False) -> tuple[dict[str, Any], str]:
    """Read a TOML file; return (document, text). Errors name the file and the TOML problem.

    With ``remember``, a text this process has parsed before is not parsed again: the
    document is a deep copy of the one kept (the caller may change it), the file is still
    read each time, so an edited file is a new text (at most `_PARSED_MAX` texts kept)."""
    p = Path(path)
    if "\x00" in str(p):
        raise ConfigError(f"{str(p)!r}: a path cannot hold a NUL byte")
    try:
        text = read_file(p, max_bytes=TOML_MAX_BYTES).decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, expected a TOML file") from None
    except (NotARegularFile, FileTooLarge) as exc:
        raise ConfigError(f"{p}: {exc.strerror}; expected a TOML file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset "
                          f"{exc.start}); expected a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if remember:
        with _PARSED_LOCK:
            kept = _PARSED.get(text)
        if kept is not None:
            return copy.deepcopy(kept), text
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively: 500 levels overflow it.
        raise ConfigError(f"{p}: arrays or inline tables nested too deep to read "
                          f"(expected at most {MAX_DEPTH} levels)") from None
    if _depth(doc) > MAX_DEPTH:   # parsed, but deep enough to overflow what walks it later
        raise ConfigError(f"{p}: tables or arrays nested more than {MAX_DEPTH} levels deep; "
                          f"expected the flat tables of the schema")
    if remember:
        kept = copy.deepcopy(doc)
        with _PARSED_LOCK:
            if text not in _PARSED and len(_PARSED) >= _PARSED_MAX:
                del _PARSED[next(iter(_PARSED))]       # the oldest
            _PARSED[text] = kept
    return doc, text


def _show_key(key: Any) -> str:
    """A key as typed when it is a plain TOML bare key, else quoted (empty, spaces, newlines)."""
    text = str(key)
    return text if text and all(c.isalnum() or c in "_-" for c in text) and text.isascii() \
        else repr(text)


def _kind_name(kind: type) -> str:
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false",
            list: "a list"}.get(kind, kind.__name__)


def _check_scalar(source: str, key: str, value: Any, kind: type, f: Field) -> Any:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail(source, key, value, _kind_name(float))
        value = float(value)
        if not math.isfinite(value):
            raise fail(source, key, value, "a finite number")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail(source, key, value, _kind_name(int))
    elif kind is bool:
        if not isinstance(value, bool):
            raise fail(source, key, value, _kind_name(bool))
    elif kind is str:
        if not isinstance(value, str):
            raise fail(source, key, value, _kind_name(str))
        if f.choices is not None and value not in f.choices:
            raise fail(source, key, value, "one of " + ", ".join(repr(c) for c in f.choices))
    if kind in (float, int):
        if f.positive and value <= 0:
            raise fail(source, key, value, "a number greater than 0")
        if f.lo is not None and value < f.lo:
            raise fail(source, key, value, f"a number >= {f.lo:g}")
        if f.hi is not None and value > f.hi:
            raise fail(source, key, value, f"a number <= {f.hi:g}")
    return value


def check_table(source: str, doc: Mapping[str, Any], schema: Table, prefix: str = "") -> dict[str, Any]:
    """Validate doc against schema; return a copy with defaults filled in.

    Raises ConfigError naming source and the dotted key on the first problem.
    """
    if not isinstance(doc, Mapping):
        raise fail(source, prefix.rstrip(".") or "<document>", doc, "a table")
    out: dict[str, Any] = {}
    if not schema.open:
        for key in doc:
            if key not in schema.fields:
                known = ", ".join(sorted(schema.fields))
                raise ConfigError(f"{source}: unknown key {prefix}{_show_key(key)}: expected one of {known}")
    for key, spec in schema.fields.items():
        dotted = prefix + key
        if key not in doc:
            if isinstance(spec, Table):
                if spec.required:
                    raise ConfigError(f"{source}: missing table [{dotted}]")
                continue
            if spec.required:
                raise ConfigError(f"{source}: missing key {dotted} ({_kind_name(spec.kind)}"
                                  f"{': ' + spec.doc if spec.doc else ''})")
            if spec.default is not None:
                out[key] = spec.default
            continue
        value = doc[key]
        if isinstance(spec, Table):
            out[key] = check_table(source, value, spec, dotted + ".")
        elif spec.kind is list:
            if not isinstance(value, list):
                raise fail(source, dotted, value, _kind_name(list) + (f" of {spec.length}" if spec.length else ""))
            if spec.length is not None and len(value) != spec.length:
                raise fail(source, dotted, value, f"a list of {spec.length} {_kind_name(spec.item or float)[2:]}s")
            out[key] = [_check_scalar(source, f"{dotted}[{i}]", v, spec.item or float, spec)
                        for i, v in enumerate(value)]
        else:
            out[key] = _check_scalar(source, dotted, value, spec.kind, spec)
    if schema.open:
        for key in doc:
            if key not in out:
                out[key] = doc[key]
    return out


# ------------------------------------------------------------------------------ TOML out
# (campaign run files, tuned gains overlays, a profile with its overlay: what tomllib reads back)

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)      # shortest repr: reads back to the same double
    if isinstance(v, str):
        return json.dumps(v)   # a JSON string is a TOML basic string (\uXXXX escapes)
    if isinstance(v, list) and not any(isinstance(x, dict) for x in v):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    raise ConfigError(f"{where} = {v!r}: expected a number, string, boolean or list of them")


def _toml_table(lines: list[str], path: list[str], table: Mapping[str, Any]) -> None:
    scalars = [(k, v) for k, v in table.items() if not isinstance(v, dict) and not _is_table_list(v)]
    if path and (scalars or not table):
        lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
    for k, v in scalars:
        lines.append(f"{_toml_key(k)} = {_toml_value(v, '.'.join(path + [k]))}")
    if scalars:
        lines.append("")
    for k, v in table.items():
        if isinstance(v, dict):
            _toml_table(lines, path + [k], v)
        elif _is_table_list(v):
            for item in v:
                lines.append("[[" + ".".join(_toml_key(p) for p in path + [k]) + "]]")
                for ik, iv in item.items():
                    lines.append(f"{_toml_key(ik)} = {_toml_value(iv, '.'.join(path + [k, ik]))}")
                lines.append("")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def scenario_toml(doc: Mapping[str, Any], *, header: str = "") -> str:
    """A scenario document as TOML that ``tomllib`` reads back to the same document.

    Tables and arrays of tables of scalars and scalar lists (what a scenario holds); floats
    are written with their shortest round-trip repr, so a re-flown run is bit-identical.
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    if lines:
        lines.append("")
    _toml_table(lines, [], doc)
    return "\n".join(lines).rstrip("\n") + "\n"
