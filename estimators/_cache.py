"""Per-object caches kept beside an object, never inside it (no attribute written into a model).

:func:`cache_of` returns a dict that lives as long as ``owner`` does (a weak reference: the cache goes
when the owner is garbage collected) and is private to ``name``. Callers key their entries on what
invalidates them (e.g. the parameters' ``_version`` counters).
"""

from __future__ import annotations

import weakref
from typing import Any

__all__ = ["cache_of"]

_CACHES: weakref.WeakKeyDictionary[Any, dict[str, dict[Any, Any]]] = weakref.WeakKeyDictionary()


def cache_of(owner: Any, name: str) -> dict[Any, Any]:
    """The cache ``name`` of ``owner`` (created empty on first use; ``owner`` must be weak-referenceable)."""
    return _CACHES.setdefault(owner, {}).setdefault(name, {})
