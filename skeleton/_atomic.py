"""One atomic file writer: write a temporary file beside the target, then rename it into place.

:func:`atomic_write` yields the temporary path; when the block ends without an exception the file gets
the mode a normal ``open(path, "w")`` would give it (the target's own mode when it exists, else
``0o666 & ~umask``; ``mkstemp`` alone would leave it ``0o600``) and replaces the target in one
``os.replace``. On any exception (``KeyboardInterrupt`` included) the temporary file is removed and the
target is untouched, so a reader never sees half a file.

This is the skeleton package's copy of :mod:`hgplvm.atomic` (``hgplvm`` and ``skeleton`` never import
each other, and both write files); keep the two the same.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_write", "umask", "default_mode"]


def umask() -> int:
    """The process's file-creation mask (read without changing it where ``/proc`` says it)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # no /proc: read it by setting and restoring it
    os.umask(mask)
    return mask


def default_mode(path: str | os.PathLike[str]) -> int:
    """The mode ``open(path, "w")`` gives: the existing file's permissions, else ``0o666 & ~umask``."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return 0o666 & ~umask()


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder (created if missing); on success give it the usual mode
    and rename it to ``path``; on failure remove it. ``suffix`` ends the temporary name (writers that
    pick a format by extension need the right one, e.g. ``".png"``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix, dir=p.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, default_mode(p))
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
