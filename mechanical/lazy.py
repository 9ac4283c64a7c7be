"""A package's front door that imports nothing until a name is used (PEP 562).

Each package's ``__init__.py`` lists its public names with the module that defines each, and takes its
``__getattr__`` and ``__dir__`` from :func:`lazy_exports`, so that ``import tracking`` stays light (no numpy, scipy,
mrcal or OpenCV until a name needs them) and ``--help`` answers at once.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` whose public names are ``exports`` (name -> module).

    A name is imported from its module on first use and kept in the package's namespace.
    """

    def __getattr__(name: str) -> object:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
