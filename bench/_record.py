"""Results records that others can rerun: machine paths in a record written as the repository's conventions."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
_ABS = re.compile(r"(?<![\w.$])/[^\s\"',;]+")


def _path(p: str) -> str:
    """An absolute path as the repository writes it: relative to the repository, ``../shared/...``, or (a
    model or output of the machine that ran the bench) ``runs/<file name>``, as bench/RESULTS.md's variables."""
    q = Path(p).resolve()
    for base, prefix in ((ROOT.parent / "shared", "../shared/"), (ROOT, "")):
        try:
            return prefix + q.relative_to(base.resolve()).as_posix()
        except ValueError:
            pass
    return "runs/" + q.name


def portable(obj: Any) -> Any:
    """``obj`` (a string, or dicts / lists / tuples of them) with every absolute path rewritten by :func:`_path`."""
    if isinstance(obj, str):
        return _ABS.sub(lambda m: _path(m.group(0)), obj)
    if isinstance(obj, dict):
        return {k: portable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [portable(v) for v in obj]
    return obj
