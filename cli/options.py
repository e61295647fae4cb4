"""Command-line flags generated from an options dataclass, so the library's defaults and docs are the CLI's.

:func:`add_options` adds one flag per field of a dataclass declared with
:func:`cameras.options.option_field`: the field's doc is the help text, its default the flag's
default, its ``choices`` the accepted values, its ``group`` the help section. By a field's type:

* ``bool``: a switch; ``--name`` sets a false-by-default field, the field's ``flag`` (e.g.
  ``--no-correlation``) clears a true-by-default one, whose help is then "do not" + its doc;
* ``tuple``: a repeatable flag, collected in order; where the field's default is not empty, the
  flag left out keeps it and ``--name none`` clears it;
* ``int``, ``float``, ``str`` (or ``type=`` for a ``None`` default): one value.

:func:`options_from_args` builds the dataclass back from the parsed arguments (the dataclass
then validates them). The destination of every flag is the field's name.

>>> import argparse
>>> from lunar_satnerf.adjust import AdjustOptions
>>> p = argparse.ArgumentParser()
>>> add_options(p, AdjustOptions)
>>> opts = options_from_args(p.parse_args(["--ratio", "0.7", "--no-correlation", "--fix", "v1"]), AdjustOptions)
>>> opts.ratio, opts.guided, opts.fix, opts.max_features == AdjustOptions().max_features
(0.7, False, ('v1',), True)
"""

from __future__ import annotations

import argparse
import dataclasses

from cameras.options import field_kind, flag_name

from .common import UsageError

__all__ = ["add_options", "options_from_args", "NONE"]

#: the value that, given alone, sets a tuple field whose default is not empty to the empty tuple
NONE = "none"


def add_options(parser: argparse.ArgumentParser, cls, *, skip=()) -> None:
    """Add a flag for every documented field of the dataclass ``cls`` (except those in ``skip``)."""
    groups = {}
    for f in dataclasses.fields(cls):
        if f.name in skip or "doc" not in f.metadata:
            continue
        title = f.metadata.get("group")
        if title is None:
            target = parser
        else:
            if title not in groups:
                groups[title] = parser.add_argument_group(title)
            target = groups[title]
        target.add_argument(flag_name(f), dest=f.name, **_argument(f))


def options_from_args(args: argparse.Namespace, cls, **extra):
    """``cls`` built from the parsed flags :func:`add_options` added (``extra`` fields as given)."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if hasattr(args, f.name) and "doc" in f.metadata:
            value = getattr(args, f.name)
            if field_kind(f) is tuple:
                if value is None:  # not given: the field's own (non-empty) default
                    continue
                if NONE in value and len(value) > 1:
                    raise UsageError(f"{flag_name(f)} {NONE} clears the list and goes alone; drop it, or drop "
                                     f"the other {flag_name(f)} values")
                value = () if list(value) == [NONE] else tuple(value)
            kwargs[f.name] = value
    kwargs.update(extra)
    return cls(**kwargs)


def _argument(f: dataclasses.Field) -> dict:
    """The ``add_argument`` keywords of field ``f``."""
    kind = field_kind(f)
    doc = f.metadata["doc"].replace("%", "%%")  # argparse formats help with %
    default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
    if kind is bool:
        return {"action": "store_false" if default else "store_true", "default": default,
                "help": f"do not {doc}" if default else doc}
    if kind is tuple:
        if not default:
            return {"action": "append", "default": [], "metavar": f.metadata.get("metavar"), "help": doc}
        # argparse appends to a non-empty default list, so the flag starts unset (None: the
        # field's default) and "none" given alone asks for the empty tuple
        return {"action": "append", "default": None, "metavar": f.metadata.get("metavar"),
                "help": f"{doc} (default {' '.join(map(str, default))}; '{NONE}' for none)"}
    out = {"type": kind, "default": default, "metavar": f.metadata.get("metavar")}
    choices = f.metadata.get("choices")
    if choices is not None:
        out["choices"] = choices
    out["help"] = doc if default is None else f"{doc} (default {default})"
    return out
