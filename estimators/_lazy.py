"""Lazy package exports: ``from estimators import DogModel`` imports :mod:`estimators.dog` (and torch) only
when the name is first used, so that ``hgplvm --help`` and other light commands start without the torch stack.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` whose public ``name`` lives in submodule ``exports[name]``.

    Parameters
    ----------
    package
        The package's ``__name__``.
    exports
        Public name -> relative submodule that defines it (``"DogModel": ".dog"``).
    """

    def __getattr__(name: str) -> Any:
        try:
            module = exports[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        return getattr(importlib.import_module(module, package), name)

    def __dir__() -> list[str]:
        return sorted(set(exports))

    return __getattr__, __dir__
