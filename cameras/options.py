"""Declared options: dataclass fields that carry their documentation, accepted values and bounds.

Every configuration dataclass of the toolkit declares its fields with :func:`option_field` and
checks an instance with :func:`validate`, so the rule for a value is written once, beside the
value, and the same words reach the error message, ``--help`` and the reference docs::

    @dataclass(frozen=True)
    class TileOptions:
        size_m: float = option_field(500.0, "tile side, metres", gt=0)
        overlap: float = option_field(0.1, "share of a tile shared with its neighbour", ge=0, lt=1)
        mode: str = option_field("fast", "how tiles are merged", ("fast", "exact"))
        scale_m: float | None = option_field(None, "map scale, metres (None: the GSD)", type=float, gt=0)

        def __post_init__(self):
            validate(self, TileError)          # the package's ValueError subclass

``validate`` checks, for every field in declaration order:

1. ``None`` is accepted only where the default is ``None`` or ``optional=True``;
2. the type, taken from the default (or ``type=``): ``bool``; ``int`` (not bool); ``float``
   (any real number, finite); ``str``; ``tuple`` (a tuple or list, of ``length=`` values);
3. ``choices`` (each item, for a sequence);
4. the bounds ``ge`` / ``gt`` / ``le`` / ``lt`` (each item, for a sequence);
5. ``check=``: a function of the value returning ``None`` when it is acceptable, or the phrase
   saying what it must be (for rules no bound states, e.g. "a file-name suffix").

It raises ``error_type`` with one message naming the option, the accepted values and the value
given: ``option 'hidden' must be >= 1, got 0``, ``--ratio must be in (0, 1], got 1.5``. How
the option is named is the caller's (``label=``, or ``where=`` for a dotted path); a field's
``flag=`` metadata gives its command-line spelling where that is not ``--name-with-dashes``,
and ``metavar=`` / ``group=`` what ``--help`` shows. Cross-field rules stay in the class's own
``__post_init__``, after the call.

Adopting it in a class that checks by hand (``lunar_satnerf.config.option_field`` is this
function, re-exported):

* a range test ``if not x > 0: raise ...`` becomes ``gt=0`` on the field; a choice test,
  ``choices``; a ``[min, max]`` pair, ``length=2`` with bounds and a ``check`` for the order;
* the hand-written checking function becomes ``validate(self, ErrorType)`` in
  ``__post_init__`` (a per-class ``check(self, where)`` becomes ``validate(self, ErrorType,
  where=where)`` plus its cross-field rules);
* a model's options section needs no call of its own: :func:`lunar_satnerf.config.make_config`
  validates every section of a configuration, the model's options included;
* with ``doc`` on every field, :func:`cli.options.add_options` generates its command-line flags
  (the defaults and help are then the library's).

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Demo:
...     count: int = option_field(4, "how many", ge=1)
...     ratio: float = option_field(0.8, "Lowe's ratio", gt=0, le=1)
...     loss: str = option_field("cauchy", "robust loss", ("cauchy", "huber"))
...     def __post_init__(self):
...         validate(self, ValueError)
>>> Demo(count=2).count
2
>>> Demo(ratio=1.5)
Traceback (most recent call last):
...
ValueError: option 'ratio' must be in (0, 1], got 1.5
>>> Demo(loss="tukey")
Traceback (most recent call last):
...
ValueError: option 'loss' must be one of cauchy, huber, got 'tukey'
>>> describe(Demo)["count"]
{'default': 4, 'doc': 'how many', 'choices': [], 'range': '>= 1'}
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

__all__ = ["option_field", "validate", "describe", "flag_name", "field_kind", "range_phrase"]

#: the metadata keys :func:`option_field` writes (a field declared otherwise has none of them)
META_KEYS = ("doc", "choices", "ge", "gt", "le", "lt", "type", "length", "optional", "check", "flag", "metavar",
             "group")

_TYPE_PHRASES = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}


def option_field(default=dataclasses.MISSING, doc: str = "", choices=None, *,
                 default_factory=dataclasses.MISSING, ge=None, gt=None, le=None, lt=None, type=None,
                 length: int | None = None, optional: bool = False, check: Callable | None = None,
                 flag: str | None = None, metavar: str | None = None, group: str | None = None):
    """A dataclass field whose documentation, accepted values and bounds travel as metadata.

    Parameters
    ----------
    default, default_factory:
        As for :func:`dataclasses.field`; a ``None`` default makes the option optional.
    doc:
        One line (or a few) saying what the option does, with its units.
    choices:
        The accepted values (of each item, for a sequence option).
    ge, gt, le, lt:
        Bounds: ``value >= ge``, ``> gt``, ``<= le``, ``< lt`` (each item, for a sequence).
    type:
        ``bool``, ``int``, ``float``, ``str`` or ``tuple`` where the default does not say it
        (a ``None`` default).
    length:
        The number of items of a sequence option.
    optional:
        ``None`` is accepted besides the declared values (implied by a ``None`` default).
    check:
        ``check(value) -> None | str``: ``None`` for an acceptable value, else what it must be.
    flag, metavar, group:
        Command line: the flag where it is not ``--name-with-dashes`` (``--no-correlation``
        for a true-by-default switch), the name of the value in `--help` (metavar) and the help section.
    """
    meta = {"doc": str(doc)}
    if choices is not None:
        meta["choices"] = tuple(choices)
    if optional:
        meta["optional"] = True
    for key, value in (("ge", ge), ("gt", gt), ("le", le), ("lt", lt), ("type", type), ("length", length),
                       ("check", check), ("flag", flag), ("metavar", metavar), ("group", group)):
        if value is not None:
            meta[key] = value
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def field_kind(f: dataclasses.Field):
    """The value type of a field: its ``type`` metadata, else the type of its default (or None)."""
    kind = f.metadata.get("type")
    if kind is not None:
        return kind
    default = f.default
    if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    for t in (bool, int, float, str, tuple):
        if isinstance(default, t):
            return t
    return None


def range_phrase(f: dataclasses.Field) -> str:
    """The bounds of a field in words: ``">= 1"``, ``"in (0, 1]"``, or ``""`` without bounds."""
    m = f.metadata
    lo = ("[", m["ge"]) if "ge" in m else ("(", m["gt"]) if "gt" in m else None
    hi = ("]", m["le"]) if "le" in m else (")", m["lt"]) if "lt" in m else None
    if lo and hi:
        return f"in {lo[0]}{_num(lo[1])}, {_num(hi[1])}{hi[0]}"
    if lo:
        return f"{'>=' if lo[0] == '[' else '>'} {_num(lo[1])}"
    if hi:
        return f"{'<=' if hi[0] == ']' else '<'} {_num(hi[1])}"
    return ""


def flag_name(f: dataclasses.Field) -> str:
    """The command-line spelling of a field: its ``flag`` metadata, else ``--name-with-dashes``."""
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def validate(instance, error_type: type = ValueError, *, label: Callable | None = None,
             where: str | None = None) -> None:
    """Check every field of the dataclass ``instance`` against its declared metadata.

    ``label(field) -> str`` names the option in messages (default ``option 'name'``);
    ``where="views"`` names it as a dotted path, ``views.count:``. Raises ``error_type`` (the
    caller's ``ValueError`` subclass) for the first field that fails, with a message naming
    the option, what it must be and the value given. Fields declared without
    :func:`option_field` metadata are checked for nothing.
    """
    if label is None:
        label = (lambda f: f"{where}.{f.name}:") if where else (lambda f: f"option {f.name!r}")
    for f in dataclasses.fields(instance):
        problem = _problem(f, getattr(instance, f.name))
        if problem is not None:
            raise error_type(f"{label(f)} must be {problem}, got {_show(getattr(instance, f.name))}")


def describe(cls) -> dict[str, dict]:
    """``{name: {"default", "doc", "choices", "range"}}`` of a dataclass's declared fields
    (what ``--help`` or a reference page lists)."""
    out = {}
    for f in dataclasses.fields(cls):
        if "doc" not in f.metadata:
            continue
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        out[f.name] = {"default": list(default) if isinstance(default, tuple) else default,
                       "doc": f.metadata["doc"], "choices": list(f.metadata.get("choices", ())),
                       "range": range_phrase(f)}
    return out


# ---- the checks -------------------------------------------------------------------------------


def _problem(f: dataclasses.Field, value) -> str | None:
    """What ``value`` must be, where it breaks the rules of field ``f``; None where it is fine."""
    m = f.metadata
    if "doc" not in m:
        return None
    if value is None:
        return None if f.default is None or m.get("optional") else "given (not None)"
    kind = field_kind(f)
    bounds = range_phrase(f)
    if kind is tuple:
        n = m.get("length")
        items = f"each {bounds}" if bounds else ""
        what = f"a sequence of {n} values" if n is not None else "a sequence"
        whole = f"{what}, {items}" if items else what
        if not isinstance(value, (tuple, list)) or (n is not None and len(value) != n):
            return whole
        values = list(value)
    else:
        if kind is not None and not _is_kind(value, kind):
            return f"{_TYPE_PHRASES.get(kind, kind.__name__)} {bounds}".rstrip()
        values, whole = [value], None
    choices = m.get("choices")
    if choices is not None and any(v not in choices for v in values):
        return "one of " + ", ".join(str(c) for c in choices)
    if bounds:
        for v in values:
            if not _is_kind(v, float) or not _within(v, m):
                return whole or bounds
    check = m.get("check")
    if check is not None:
        return check(value)
    return None


def _is_kind(value, kind) -> bool:
    if kind is bool:
        return isinstance(value, (bool, np.bool_))
    if kind is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if kind is float:
        return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
                and math.isfinite(value))
    return isinstance(value, kind)


def _within(v, m) -> bool:
    return (("ge" not in m or v >= m["ge"]) and ("gt" not in m or v > m["gt"])
            and ("le" not in m or v <= m["le"]) and ("lt" not in m or v < m["lt"]))


def _num(x) -> str:
    return format(x, "g") if isinstance(x, float) else str(x)


def _show(value) -> str:
    if isinstance(value, np.generic):
        value = value.item()
    return repr(value)
