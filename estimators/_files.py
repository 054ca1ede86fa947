"""Atomic file writes shared by the estimators' savers (nothing half-written is ever left at the target).

:func:`atomic_write` is :func:`hgplvm.atomic.atomic_write` (files get the mode a plain ``open`` would give).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from contextlib import AbstractContextManager

__all__ = ["atomic_write", "savez_atomic", "jsonable"]


def atomic_write(path: str | os.PathLike[str], *, suffix: str = ".tmp") -> AbstractContextManager[Path]:
    """:func:`hgplvm.atomic.atomic_write`, imported when first used (so that importing this module, e.g. for
    the command line's ``--help``, does not import torch through the ``hgplvm`` package)."""
    from hgplvm.atomic import atomic_write as write

    return write(path, suffix=suffix)


def savez_atomic(path: str | os.PathLike[str], arrays: Mapping[str, Any] | None = None, /, *,
                 compressed: bool = False, **more: Any) -> Path:
    """Write ``arrays`` (a mapping, and/or keywords) to the ``.npz`` file ``path`` through a temporary file in
    the same folder and a rename.

    The folder is created if missing; on any error the temporary file is removed and the target is untouched.
    Returns the path written.
    """
    p = Path(path)
    with atomic_write(p, suffix=".tmp.npz") as tmp, open(tmp, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **{**(arrays or {}), **more})
    return p


def jsonable(x: Any) -> Any:
    """``x`` with numpy arrays and scalars turned into lists and Python numbers, mapping keys into strings
    (for ``json.dumps``)."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


