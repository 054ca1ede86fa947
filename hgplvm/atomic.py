"""One atomic file writer: write a temporary file beside the target, then rename it into place.

:func:`atomic_write` yields the temporary path; when the block ends without an exception the file gets
the mode a normal ``open(path, "w")`` would give it (the target's own mode when it exists, else
``0o666 & ~umask``; ``mkstemp`` alone would leave it ``0o600``) and replaces the target in one
``os.replace``. On any exception (``KeyboardInterrupt`` included) the temporary file is removed and the
target is untouched, so a reader never sees half a file. Ctrl-C (``SIGINT``) arriving inside the block is
deferred (:func:`deferred_interrupt`): the write finishes, or fails on its own, and the
``KeyboardInterrupt`` is raised when the block is left, so an interrupt never lands inside a serialiser
(safetensors reads tensor memory through raw pointers) and the target is the old file or the whole new one.

``SIGKILL`` cannot be caught, so a killed writer leaves its temporary file. The temporary names say whose
they are: ``.<name>.<pid>.<random><suffix>`` beside the target. After each successful replace the
temporaries of the same target whose writer is gone (a process id no longer running, or this process
outside the block that made them; names without a process id, from before) are removed
(:func:`stale_temporaries`); a temporary of a writer that is still running is left alone.

``skeleton`` keeps a copy of this module (``skeleton/_atomic.py``): ``hgplvm`` and ``skeleton`` never
import each other, and both write files. ``estimators`` uses this one.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "umask", "default_mode", "deferred_interrupt", "stale_temporaries"]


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
def deferred_interrupt() -> Iterator[None]:
    """Hold back ``SIGINT`` inside the block and deliver it (once) when the block is left: the handler that was
    in place runs then (Python's raises ``KeyboardInterrupt``). A second ``SIGINT`` inside the block raises
    ``KeyboardInterrupt`` at once. Outside the main thread, where no handler can be installed, the block runs
    unprotected."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        if caught:  # a second Ctrl-C: the user insists, stop now (atomic_write still removes its file)
            raise KeyboardInterrupt
        caught.append(signum)

    try:
        old = signal.signal(signal.SIGINT, hold)
    except (ValueError, OSError):  # no signal handling here (not the main interpreter)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if caught and old is not signal.SIG_IGN:
        if callable(old):
            old(signal.SIGINT, None)
        else:  # SIG_DFL, or a handler installed outside Python
            raise KeyboardInterrupt


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # someone else's process, or cannot tell: leave its file
        return True
    return True


def stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Temporary files of ``path`` left by writers that are gone: ``.<name>.<pid>.<random><suffix>`` with a
    process id that is not running (or is this one: its own blocks have ended), and the ``.tmp`` names of the
    writers before (``.<name>.<random>.tmp``, ``<name>.<random>.tmp``, with an extension after it or not)."""
    target = Path(path)
    name = re.escape(target.name)
    with_pid = re.compile(r"\." + name + r"\.(\d+)\.[A-Za-z0-9_]{8}(?:\.[^/]*)?")
    # (only ".tmp" names of the writers before: a user's ".<name>.<8 letters>.png" is not touched)
    before = re.compile(r"\.?" + name + r"\.[a-z0-9_]{8}\.tmp(?:\.[A-Za-z0-9]+)?")
    out = []
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return []
    for e in entries:
        m = with_pid.fullmatch(e.name)
        if m is not None:
            pid = int(m.group(1))
            if pid == os.getpid() or not _running(pid):
                out.append(Path(e.path))
        elif before.fullmatch(e.name):
            out.append(Path(e.path))
    return out


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder (created if missing); on success give it the usual mode,
    rename it to ``path`` and remove the stale temporaries of ``path``; on failure remove it. ``SIGINT``
    inside the block is deferred to its end. ``suffix`` ends the temporary name (writers that pick a format
    by extension need the right one, e.g. ``".png"``)."""
    p = Path(path)
    with deferred_interrupt():
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{p.name}.{os.getpid()}.", suffix=suffix, dir=p.parent)
        os.close(fd)
        tmp = Path(name)
        try:
            yield tmp
            os.chmod(tmp, default_mode(p))
            os.replace(tmp, p)
        finally:
            tmp.unlink(missing_ok=True)
        for old in stale_temporaries(p):
            with contextlib.suppress(OSError):
                old.unlink()
