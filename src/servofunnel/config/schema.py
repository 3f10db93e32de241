"""A small declarative schema framework for TOML experiment configs.

One job: the declarative schema framework (node types, validation with one-line errors,
overrides, TOML writing, the Markdown reference of a schema); it imports nothing of the
rest of the package.

A schema is a tree of three node types:

* :class:`Field` -- one value: a number (``float``), an integer (``int``), a boolean
  (``bool``), a string (``str``) or a list of one of these (:class:`ListOf`), with a default
  (or :data:`REQUIRED`) and optional bounds (``ge``, ``gt``, ``le``, ``lt``) or choices;
* :class:`Section` -- a table of named nodes;
* :class:`Variant` -- a table whose layout is picked by a string key, e.g.
  ``type = "funnel_exponential"`` selects one of several :class:`Section` options.

:func:`validate` checks a parsed TOML document against a schema and returns a *resolved*
config: every default filled in, integers converted to floats where a number is expected,
keys in schema order. Everything wrong is reported as a :class:`ConfigError`, whose message
is one line naming the dotted field and what is accepted::

    controller.funnel.c: must be > 0, got -1.0
    bench.sensor.kind: must be one of 'encoder', 'ideal', got 'foo'
    rate: expected a number, got 'fast'
    controller.fundel: unknown key (known: feedback, feedforward); did you mean 'funnel'?

:func:`load_toml` reads a file (syntax errors name file, line and column),
:func:`apply_overrides` applies ``dotted.key=value`` command-line overrides,
:func:`dump_toml` writes a resolved config back as TOML, and :func:`describe` renders a
schema as a Markdown reference table.

Absent optional values (a :class:`Field` with ``default=None``, an optional
:class:`Section` or :class:`Variant`) resolve to ``None``. TOML has no null, so
:func:`dump_toml` omits ``None`` entries; validating the dumped text gives ``None`` again.
"""

from __future__ import annotations

import copy
import datetime as _dt
import difflib
import math
import os
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.errors import UserError

__all__ = [
    "REQUIRED",
    "ConfigError",
    "Field",
    "ListOf",
    "Section",
    "Variant",
    "apply_overrides",
    "describe",
    "dump_toml",
    "load_config",
    "load_toml",
    "validate",
]


class _Required:
    """Sentinel type of :data:`REQUIRED`."""

    _instance: _Required | None = None

    def __new__(cls) -> _Required:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "REQUIRED"

    def __copy__(self) -> _Required:
        return self

    def __deepcopy__(self, memo: dict) -> _Required:
        return self


REQUIRED: Any = _Required()
"""Default marking a :class:`Field` that must be given."""


class ConfigError(UserError):
    """An invalid configuration value, key or file.

    Parameters
    ----------
    path : str
        Dotted path of the offending field (``""`` for the whole document).
    message : str
        What is wrong and what is accepted (one line).
    file : str, optional
        The file the configuration came from.
    line, column : int, optional
        Position in ``file`` (TOML syntax errors).

    Notes
    -----
    ``str(err)`` is one line: ``file:line:column: path: message`` with absent parts left
    out.
    """

    def __init__(
        self,
        path: str,
        message: str,
        *,
        file: str | None = None,
        line: int | None = None,
        column: int | None = None,
    ) -> None:
        self.path = path
        self.message = " ".join(str(message).split())
        self.file = file
        self.line = line
        self.column = column
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = []
        if self.file is not None:
            loc = str(self.file)
            if self.line is not None:
                loc += f":{self.line}"
                if self.column is not None:
                    loc += f":{self.column}"
            parts.append(loc)
        if self.path:
            parts.append(self.path)
        parts.append(self.message)
        return ": ".join(parts)

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild_error, (self.path, self.message, self.file, self.line, self.column))

    def with_file(self, file: str | os.PathLike[str]) -> ConfigError:
        """A copy of this error located in ``file`` (unless it already names a file).

        Parameters
        ----------
        file : str or os.PathLike
            The configuration file.

        Returns
        -------
        ConfigError
        """
        if self.file is not None:
            return self
        return ConfigError(
            self.path, self.message, file=os.fspath(file), line=self.line, column=self.column
        )


def _rebuild_error(path: str, message: str, file: Any, line: Any, column: Any) -> ConfigError:
    return ConfigError(path, message, file=file, line=line, column=column)


# -- rendering helpers ---------------------------------------------------------------------

_SCALAR_TYPES = (float, int, bool, str)
_TYPE_NAMES = {float: "number", int: "integer", bool: "boolean", str: "string"}
_TYPE_PLURALS = {float: "numbers", int: "integers", bool: "booleans", str: "strings"}


def _show(value: Any) -> str:
    """A value as the user would have written it, for error messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, (list, tuple)):
        return f"a list of length {len(value)}"
    if isinstance(value, (str, float)):
        return repr(value)
    return str(value)


def _num(b: float) -> str:
    if isinstance(b, float) and b.is_integer() and abs(b) < 1e16:
        return str(int(b))
    return repr(b)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# -- schema nodes --------------------------------------------------------------------------


@dataclass(frozen=True)
class ListOf:
    """Type of a list-valued :class:`Field`.

    Parameters
    ----------
    item : type
        Element type: ``float``, ``int``, ``bool`` or ``str``.
    min_len, max_len : int, optional
        Inclusive bounds on the length.
    """

    item: type
    min_len: int | None = None
    max_len: int | None = None

    def __post_init__(self) -> None:
        if self.item not in _SCALAR_TYPES:
            raise TypeError(f"ListOf.item: must be float, int, bool or str, got {self.item!r}")
        for name in ("min_len", "max_len"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
                raise ValueError(f"ListOf.{name}: must be a non-negative integer, got {v!r}")
        if self.min_len is not None and self.max_len is not None and self.min_len > self.max_len:
            raise ValueError(f"ListOf: min_len {self.min_len} > max_len {self.max_len}")

    def describe(self) -> str:
        """Human-readable type, e.g. ``list of 2 numbers``.

        Returns
        -------
        str
        """
        what = _TYPE_PLURALS[self.item]
        lo, hi = self.min_len, self.max_len
        if lo is not None and lo == hi:
            return f"list of {lo} {what}"
        if lo is not None and hi is not None:
            return f"list of {lo} to {hi} {what}"
        if lo is not None:
            return f"list of at least {lo} {what}"
        if hi is not None:
            return f"list of at most {hi} {what}"
        return f"list of {what}"


@dataclass(frozen=True)
class Field:
    """One configuration value.

    Parameters
    ----------
    type : type or ListOf
        ``float`` (any number; integers are converted, booleans rejected), ``int``,
        ``bool``, ``str``, or :class:`ListOf`.
    default : object
        Value used when the key is absent; :data:`REQUIRED` (the default) makes the key
        mandatory; ``None`` makes it optional with no value.
    ge, gt, le, lt : float, optional
        Bounds (``>=``, ``>``, ``<=``, ``<``) for numbers and integers; for lists they hold
        for every element. At most one lower and one upper bound.
    choices : sequence, optional
        The accepted values (for lists: of every element).
    finite : bool
        Reject ``nan`` and ``inf`` for numbers (default True).
    doc : str
        One-line description (used by :func:`describe`).

    Raises
    ------
    TypeError, ValueError
        If the field definition itself is inconsistent (including a default that fails
        its own constraints).
    """

    type: type | ListOf
    default: Any = REQUIRED
    _: KW_ONLY
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: Sequence[Any] | None = None
    finite: bool = True
    doc: str = ""

    def __post_init__(self) -> None:
        base = self.type.item if isinstance(self.type, ListOf) else self.type
        if base not in _SCALAR_TYPES:
            raise TypeError(f"Field.type: must be float, int, bool, str or ListOf, got {base!r}")
        bounds = {k: getattr(self, k) for k in ("ge", "gt", "le", "lt")}
        if any(v is not None for v in bounds.values()) and base not in (float, int):
            raise TypeError(f"Field: bounds only apply to numbers, not {_TYPE_NAMES[base]}s")
        if self.ge is not None and self.gt is not None:
            raise ValueError("Field: give at most one of ge, gt")
        if self.le is not None and self.lt is not None:
            raise ValueError("Field: give at most one of le, lt")
        if self.choices is not None:
            choices = tuple(_check_scalar(base, c, "choices", False) for c in self.choices)
            object.__setattr__(self, "choices", choices)
            if not choices:
                raise ValueError("Field.choices: must not be empty")
        if self.default is not REQUIRED and self.default is not None:
            try:
                value = _check_field(self, self.default, "default")
            except ConfigError as exc:
                raise ValueError(f"Field: invalid default: {exc}") from None
            object.__setattr__(self, "default", value)

    @property
    def type_name(self) -> str:
        """Human-readable type (``number``, ``list of 2 numbers``, ...)."""
        if isinstance(self.type, ListOf):
            return self.type.describe()
        return _TYPE_NAMES[self.type]

    def constraint(self) -> str:
        """The accepted range or choices as text (``""`` if unconstrained).

        Returns
        -------
        str
            E.g. ``"> 0"``, ``"in [0, 1)"``, ``"one of 'a', 'b'"``.
        """
        if self.choices is not None:
            return "one of " + ", ".join(_show(c) for c in self.choices)
        lo = hi = None
        if self.ge is not None or self.gt is not None:
            lo = ("[", self.ge) if self.ge is not None else ("(", self.gt)
        if self.le is not None or self.lt is not None:
            hi = ("]", self.le) if self.le is not None else (")", self.lt)
        if lo and hi:
            return f"in {lo[0]}{_num(lo[1])}, {_num(hi[1])}{hi[0]}"
        if lo:
            return f"{'>=' if lo[0] == '[' else '>'} {_num(lo[1])}"
        if hi:
            return f"{'<=' if hi[0] == ']' else '<'} {_num(hi[1])}"
        return ""


@dataclass(frozen=True)
class Section:
    """A table of named schema nodes.

    Parameters
    ----------
    fields : mapping of str to Field, Section or Variant
        The keys of the table, in the order of the resolved config.
    doc : str
        One-line description.
    optional : bool
        If True, an absent table resolves to ``None``; otherwise an absent table is
        treated as empty (its defaults are filled in, its required fields reported).
    """

    fields: Mapping[str, Node]
    doc: str = ""
    _: KW_ONLY
    optional: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "fields", dict(self.fields))
        for k, v in self.fields.items():
            if not isinstance(k, str) or not k:
                raise TypeError(f"Section: keys must be non-empty strings, got {k!r}")
            if not isinstance(v, (Field, Section, Variant)):
                raise TypeError(
                    f"Section field {k!r}: must be Field, Section or Variant, "
                    f"got {type(v).__name__}"
                )


@dataclass(frozen=True)
class Variant:
    """A table whose layout is selected by a string key (a tagged union).

    Parameters
    ----------
    key : str
        The selecting key, e.g. ``"type"``.
    options : mapping of str to Section
        Option name -> the layout of the remaining keys.
    default : str, optional
        Option used when the key is absent (otherwise the key is required).
    optional : bool
        If True, an absent table resolves to ``None``.
    doc : str
        One-line description.
    """

    key: str = "type"
    options: Mapping[str, Section] = field(default_factory=dict)
    _: KW_ONLY
    default: str | None = None
    optional: bool = False
    doc: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", dict(self.options))
        if not self.options:
            raise ValueError("Variant.options: must not be empty")
        for name, sec in self.options.items():
            if not isinstance(sec, Section):
                raise TypeError(f"Variant option {name!r}: must be a Section")
            if self.key in sec.fields:
                raise ValueError(f"Variant option {name!r}: must not define the key {self.key!r}")
        if self.default is not None and self.default not in self.options:
            raise ValueError(
                f"Variant.default: must be one of {self._choices()}, got {self.default!r}"
            )

    def _choices(self) -> str:
        return ", ".join(repr(k) for k in self.options)

    def selector(self) -> Field:
        """The selecting key as a string :class:`Field`.

        Returns
        -------
        Field
        """
        return Field(
            str,
            REQUIRED if self.default is None else self.default,
            choices=tuple(self.options),
            doc="selects the option (the keys below that name it)",
        )


Node = Field | Section | Variant


# -- validation ----------------------------------------------------------------------------


def _check_scalar(ftype: type, value: Any, path: str, finite: bool) -> Any:
    if ftype is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ConfigError(path, f"expected a number, got {_show(value)}")
        value = float(value)
        if finite and not math.isfinite(value):
            raise ConfigError(path, f"must be finite, got {_show(value)}")
        return value
    if ftype is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(path, f"expected an integer, got {_show(value)}")
        return int(value)
    if ftype is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(path, f"expected true or false, got {_show(value)}")
        return bool(value)
    if not isinstance(value, str):
        raise ConfigError(path, f"expected a string, got {_show(value)}")
    return value


def _check_constraints(f: Field, value: Any, path: str) -> None:
    if f.choices is not None:
        if value not in f.choices:
            raise ConfigError(path, f"must be {f.constraint()}, got {_show(value)}")
        return
    ok = (
        (f.ge is None or value >= f.ge)
        and (f.gt is None or value > f.gt)
        and (f.le is None or value <= f.le)
        and (f.lt is None or value < f.lt)
    )
    if not ok:
        raise ConfigError(path, f"must be {f.constraint()}, got {_show(value)}")


def _check_field(f: Field, value: Any, path: str) -> Any:
    if isinstance(f.type, ListOf):
        lt = f.type
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, f"expected a {lt.describe()}, got {_show(value)}")
        n = len(value)
        if (lt.min_len is not None and n < lt.min_len) or (
            lt.max_len is not None and n > lt.max_len
        ):
            raise ConfigError(path, f"expected a {lt.describe()}, got {n}")
        out = []
        for i, item in enumerate(value):
            p = f"{path}[{i}]"
            v = _check_scalar(lt.item, item, p, f.finite)
            _check_constraints(f, v, p)
            out.append(v)
        return out
    v = _check_scalar(f.type, value, path, f.finite)
    _check_constraints(f, v, path)
    return v


def _unknown_key(path: str, key: str, known: Iterable[str]) -> ConfigError:
    known = list(known)
    msg = f"unknown key (known: {', '.join(known) or 'none'})"
    close = difflib.get_close_matches(key, known, n=1)
    if close:
        msg += f"; did you mean {close[0]!r}?"
    return ConfigError(_join(path, key), msg)


def _expect_table(value: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(path, f"expected a table, got {_show(value)}")
    return value


def _validate_section(sec: Section, table: Mapping[str, Any], path: str, skip: str | None) -> dict:
    for key in table:
        if key != skip and key not in sec.fields:
            raise _unknown_key(path, key, ([skip] if skip else []) + list(sec.fields))
    return {
        key: _validate_node(node, table.get(key), _join(path, key), key in table)
        for key, node in sec.fields.items()
    }


def _validate_node(node: Node, value: Any, path: str, present: bool) -> Any:
    present = present and value is not None
    if isinstance(node, Field):
        if not present:
            if node.default is REQUIRED:
                what = f"a {node.type_name}"
                if node.constraint():
                    what += f" {node.constraint()}"
                raise ConfigError(path, f"required field missing: expected {what}")
            return copy.deepcopy(node.default)
        return _check_field(node, value, path)
    if not present:
        if node.optional:
            return None
        value = {}
    table = _expect_table(value, path)
    if isinstance(node, Section):
        return _validate_section(node, table, path, None)
    kpath = _join(path, node.key)
    if node.key in table:
        choice = table[node.key]
        if not isinstance(choice, str) or choice not in node.options:
            raise ConfigError(kpath, f"must be one of {node._choices()}, got {_show(choice)}")
    elif node.default is not None:
        choice = node.default
    else:
        raise ConfigError(kpath, f"required field missing: expected one of {node._choices()}")
    rest = _validate_section(node.options[choice], table, path, node.key)
    return {node.key: choice, **rest}


def validate(schema: Section | Variant, data: Mapping[str, Any], path: str = "") -> dict:
    """Check ``data`` against ``schema`` and return the resolved config.

    Parameters
    ----------
    schema : Section or Variant
        The schema of the document.
    data : mapping
        The parsed document (e.g. from :func:`load_toml`).
    path : str
        Dotted path of ``data`` inside a larger document (prefix of error paths).

    Returns
    -------
    dict
        A new dict: keys in schema order, defaults filled in, numbers as ``float``, lists
        as ``list``; absent optional values ``None``.

    Raises
    ------
    ConfigError
        At the first problem: unknown key, missing required field, wrong type (booleans are
        not numbers), value out of range or not among the choices.
    """
    if not isinstance(schema, (Section, Variant)):
        raise TypeError(f"schema: must be a Section or Variant, got {type(schema).__name__}")
    result = _validate_node(schema, _expect_table(data, path), path, True)
    return result if result is not None else {}


# -- files and overrides -------------------------------------------------------------------

_TOML_POS = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a TOML file.

    Parameters
    ----------
    path : str or os.PathLike
        The file.

    Returns
    -------
    dict
        The parsed document.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not UTF-8, or is not valid TOML (the error names
        the file, line and column).
    """
    p = os.fspath(path)
    try:
        raw = Path(p).read_bytes()
    except FileNotFoundError:
        raise ConfigError("", "no such file", file=p) from None
    except OSError as exc:
        raise ConfigError("", f"cannot read file ({exc.strerror or exc})", file=p) from None
    try:
        text = raw.decode("utf-8-sig")  # a leading BOM (Windows editors) is no error
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"not valid UTF-8 (byte {exc.start})", file=p) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = _TOML_POS.search(msg)
        line = column = None
        if m:
            line, column = int(m.group(1)), int(m.group(2))
            msg = msg[: m.start()]
        elif "end of document" in msg:
            line = text.count("\n") + 1
            column = len(text) - (text.rfind("\n") + 1) + 1
        raise ConfigError("", f"invalid TOML: {msg}", file=p, line=line, column=column) from None


def _parse_literal(raw: str) -> Any:
    """A TOML literal (``1``, ``2.5``, ``true``, ``"x"``, ``[1, 2]``), else the bare string."""
    try:
        doc = tomllib.loads(f"v = {raw}")
    except tomllib.TOMLDecodeError:
        return raw
    if set(doc) != {"v"}:
        return raw
    return doc["v"]


def _children(node: Node, table: Mapping[str, Any], path: str) -> dict[str, Node]:
    if isinstance(node, Section):
        return dict(node.fields)
    assert isinstance(node, Variant)
    choice = table.get(node.key, node.default)
    kids: dict[str, Node] = {node.key: node.selector()}
    if choice is None:
        return kids
    if not isinstance(choice, str) or choice not in node.options:
        raise ConfigError(
            _join(path, node.key), f"must be one of {node._choices()}, got {_show(choice)}"
        )
    kids.update(node.options[choice].fields)
    return kids


def apply_overrides(
    data: Mapping[str, Any], overrides: Iterable[str], schema: Section | Variant
) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides to a parsed document.

    Parameters
    ----------
    data : mapping
        The parsed document (not modified).
    overrides : iterable of str
        Items ``"a.b=value"``, applied in order. ``value`` is parsed as a TOML literal
        (``1``, ``0.5``, ``true``, ``"text"``, ``[1, 2]``, ``{x = 1}``); anything that is
        not a TOML literal is taken as a bare string (``kind=encoder``).
    schema : Section or Variant
        The document's schema: every path must exist in it. Inside a :class:`Variant` the
        selected option decides which keys exist (set its key first to switch options).

    Returns
    -------
    dict
        A deep copy of ``data`` with the overrides applied (missing tables are created).
        Values are not validated here; call :func:`validate` on the result.

    Raises
    ------
    ConfigError
        If an item is not of the form ``key=value`` or its path is not in the schema.
    """
    out = copy.deepcopy(dict(data))
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        segments = key.split(".")
        if not sep or not key or not all(s.strip() for s in segments):
            raise ConfigError(item, "override must have the form dotted.key=value")
        segments = [s.strip() for s in segments]
        value = _parse_literal(raw.strip())
        node: Node = schema
        table: dict[str, Any] = out
        prefix = ""
        for i, seg in enumerate(segments):
            here = _join(prefix, seg)
            kids = _children(node, table, prefix)
            if seg not in kids:
                if isinstance(node, Variant) and node.key not in table and node.default is None:
                    raise ConfigError(
                        here,
                        f"unknown until {_join(prefix, node.key)} is set "
                        f"(one of {node._choices()})",
                    )
                raise _unknown_key(prefix, seg, kids)
            child = kids[seg]
            if i == len(segments) - 1:
                table[seg] = value
                break
            if isinstance(child, Field):
                raise ConfigError(here, f"is a {child.type_name}, not a table")
            sub = table.get(seg)
            if sub is None:
                sub = table[seg] = {}
            elif not isinstance(sub, dict):
                raise ConfigError(here, f"expected a table, got {_show(sub)}")
            node, table, prefix = child, sub, here
    return out


def load_config(
    path: str | os.PathLike[str], schema: Section | Variant, overrides: Iterable[str] = ()
) -> dict[str, Any]:
    """Read, override and validate a TOML config file.

    Parameters
    ----------
    path : str or os.PathLike
        The TOML file.
    schema : Section or Variant
        Its schema.
    overrides : iterable of str
        ``dotted.key=value`` items (see :func:`apply_overrides`).

    Returns
    -------
    dict
        The resolved config.

    Raises
    ------
    ConfigError
        Naming the file and the offending field.
    """
    data = load_toml(path)
    try:
        return validate(schema, apply_overrides(data, overrides, schema))
    except ConfigError as exc:
        raise exc.with_file(path) from None


# -- writing TOML --------------------------------------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
            "\r": "\\r"}


def _quote(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _key(k: Any) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys must be strings, got {k!r}")
    return k if _BARE_KEY.fullmatch(k) else _quote(k)


def _literal(v: Any, where: str) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(v, str):
        return _quote(v)
    if isinstance(v, (_dt.datetime, _dt.date, _dt.time)):
        return v.isoformat()
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_literal(x, f"{where}[{i}]") for i, x in enumerate(v)) + "]"
    if isinstance(v, Mapping):
        items = [
            f"{_key(k)} = {_literal(x, _join(where, k))}" for k, x in v.items() if x is not None
        ]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    if v is None:
        raise TypeError(f"{where}: TOML has no null; None is only allowed as a table value")
    raise TypeError(f"{where}: cannot write a {type(v).__name__} as TOML")


def _emit(table: Mapping[str, Any], keys: list[str], lines: list[str]) -> None:
    scalars = [(k, v) for k, v in table.items() if v is not None and not isinstance(v, Mapping)]
    tables = [(k, v) for k, v in table.items() if isinstance(v, Mapping)]
    if keys and (scalars or not tables):
        if lines:
            lines.append("")
        lines.append("[" + ".".join(_key(k) for k in keys) + "]")
    where = ".".join(keys)
    for k, v in scalars:
        lines.append(f"{_key(k)} = {_literal(v, _join(where, k))}")
    for k, v in tables:
        _emit(v, [*keys, k], lines)


def dump_toml(data: Mapping[str, Any]) -> str:
    """Write a (resolved) config as TOML text.

    Parameters
    ----------
    data : mapping
        Nested mappings of ``str`` keys to numbers, booleans, strings, dates/times, lists
        and tables. ``None`` values in tables are omitted (TOML has no null).

    Returns
    -------
    str
        TOML text; ``tomllib.loads(dump_toml(d))`` equals ``d`` without its ``None``
        entries (floats are written with ``repr``, so they round-trip exactly; tuples and
        numpy arrays come back as lists).

    Raises
    ------
    TypeError
        For values TOML cannot represent (``None`` inside a list, arbitrary objects).
    """
    lines: list[str] = []
    _emit(data, [], lines)
    return "\n".join(lines) + "\n" if lines else ""


# -- documentation -------------------------------------------------------------------------


def _md(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _rows(node: Node, path: str, note: str, rows: list[tuple[str, ...]]) -> None:
    if isinstance(node, Field):
        if node.default is REQUIRED:
            default = "required"
        elif node.default is None:
            default = "unset"
        else:
            default = f"`{_md(_literal(node.default, path))}`"
        rng = node.constraint()
        if rng and isinstance(node.type, ListOf):
            rng = "each " + rng
        rng = _md(rng)
        rows.append((f"`{path}`", node.type_name, default, rng, _md(note + node.doc).strip()))
        return
    if isinstance(node, Section):
        if path:
            kind = "table (optional)" if node.optional else "table"
            rows.append((f"`{path}`", kind, "", "", _md(note + node.doc)))
        for k, child in node.fields.items():
            _rows(child, _join(path, k), "", rows)
        return
    if path:
        kind = "table (optional)" if node.optional else "table"
        rows.append((f"`{path}`", kind, "", "", _md(note + node.doc)))
    _rows(node.selector(), _join(path, node.key), "", rows)
    for name, sec in node.options.items():
        cond = f"(when `{_join(path, node.key)} = \"{name}\"`) "
        if sec.doc:
            label = f"`{_join(path, node.key)} = \"{name}\"`"
            rows.append((label, "option", "", "", _md(sec.doc)))
        for k, child in sec.fields.items():
            _rows(child, _join(path, k), cond, rows)


def describe(schema: Section | Variant, *, title: str | None = None) -> str:
    """Render a schema as a Markdown reference table.

    Parameters
    ----------
    schema : Section or Variant
        The schema.
    title : str, optional
        A level-2 heading put above the table.

    Returns
    -------
    str
        Markdown: one row per field and table, columns *field* (dotted path), *type*,
        *default*, *range* (bounds or choices) and *description*. Fields of a
        :class:`Variant` option are marked with the option that enables them.
    """
    rows: list[tuple[str, ...]] = []
    _rows(schema, "", "", rows)
    out = []
    if title:
        out += [f"## {title}", ""]
    if schema.doc:
        out += [schema.doc, ""]
    out.append("| field | type | default | range | description |")
    out.append("|---|---|---|---|---|")
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"
