"""Lazy package exports (PEP 562): ``import cameras`` stays cheap, names load on first use.

A package lists ``{name: submodule}`` and binds the pair this returns as its module-level
``__getattr__`` and ``__dir__``. The first access imports the submodule and caches the value in
the package's globals, so later accesses are plain attribute lookups. ``cameras``, ``dem``,
``lunar_satnerf`` and ``lunar_satnerf.scene`` share it (the camera layer is the base every other
package already imports).
"""

from __future__ import annotations

import importlib

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict[str, str], namespace: dict, extra=()):
    """``(__getattr__, __dir__)`` for ``package`` whose globals are ``namespace``.

    ``exports`` maps each public name to the submodule (relative to ``package``) defining it;
    ``extra`` adds names defined in the package itself to ``dir()``.
    """

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{module}", package), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(exports) | set(extra))

    return __getattr__, __dir__
