"""Reading 3D joints (keypoints) from the files that keypoint tools write: ``.npz``, ``.npy``, CSV, JSON.

Every layout gives joints ``(T, P, 3)`` in metres (camera space, NaN = missing), optional confidences
``(T, P)`` in [0, 1], optional point names and an optional frame rate. The layouts:

``.npz``
    ``joints`` (T, P, 3); optional ``confidence`` (T, P), ``joint_names`` (or ``names``) (P,) and ``fps``
    (a scalar), as ``hgplvm frontend predict`` writes.
``.npy``
    The joints array alone, (T, P, 3) (or (P, 3) for one frame).
``.csv``
    One row per frame after a header row; per point the columns ``<name>_x``, ``<name>_y``, ``<name>_z``
    (metres) and optionally ``<name>_confidence`` (or ``_score`` / ``_likelihood``); optional ``frame`` and
    ``time`` (seconds; a regular step gives the frame rate) columns. An empty cell or ``nan`` is a missing
    value; lines starting with ``#`` are skipped; ``<name>_error`` and ``<name>_ncams`` (anipose) are ignored.
``.json``
    An object ``{"joints": [[[x, y, z] or null, ...], ...], "confidence": [[c, ...], ...], "names": [...],
    "fps": 30}``; only ``joints`` is required; ``null`` marks a missing point.

With ``point_names`` (the model's points: joints, then end sites) named points are put in the model's
order and points the file lacks become missing; unknown names are refused.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["JointsFile", "JointsFileError", "read_joints", "model_points"]

_CONF_SUFFIXES = ("_confidence", "_score", "_likelihood")
_IGNORED_SUFFIXES = ("_error", "_ncams")


class JointsFileError(ValueError):
    """A joints file that cannot be read (names the file and, where known, the line or array)."""


@dataclass(frozen=True)
class JointsFile:
    """What a joints file holds.

    Attributes
    ----------
    joints : (T, P, 3) float64
        Metres; NaN marks a missing point.
    confidence : (T, P) float64 or None
        Per-point confidence in [0, 1].
    names : tuple of str or None
        Point names, in the order of ``joints``.
    fps : float or None
        Frame rate (frames per second) when the file states it.
    """

    joints: np.ndarray
    confidence: np.ndarray | None
    names: tuple[str, ...] | None
    fps: float | None


def model_points(model: Any) -> tuple[list[tuple[str, ...]], int]:
    """The points of a dog model's skeleton (anything with a ``skeleton``: a model, a feature layout) for
    :func:`read_joints`: each with its accepted names (an end site ``<parent>Site`` or ``<parent>_end``),
    joints first, and how many of them are joints."""
    sk = model.skeleton
    points: list[tuple[str, ...]] = [(n,) for n in sk.names]
    points += [(e, sk.names[p] + "_end") for e, p in zip(sk.end_site_names, sk.end_site_parents.tolist(), strict=True)]
    return points, len(sk.names)


def read_joints(path: str | os.PathLike[str], point_names: Sequence[str | Sequence[str]] | None = None,
                num_joints: int | None = None) -> JointsFile:
    """Read a joints file (``.npz``, ``.npy``, ``.csv`` or ``.json``; see the module docstring).

    Parameters
    ----------
    path
        The file.
    point_names
        The model's points (joints, then end sites), each a name or a tuple of accepted names (an end site
        is ``<parent>Site`` or ``<parent>_end``): named points are put in this order; a point the file
        lacks is missing (NaN, confidence 0).
    num_joints
        How many of ``point_names`` are joints: a file that names no end site gives joints only.

    Raises
    ------
    JointsFileError
        Unreadable file, wrong shapes, infinite values, confidences outside [0, 1], unknown point names.
    """
    p = Path(path)
    if not p.is_file():
        raise JointsFileError(f"no joints file at {p}")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            X = np.load(p, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise JointsFileError(f"{p}: not a readable .npy ({e})") from None
        C, names, fps = None, None, None
    elif suffix == ".npz":
        X, C, names, fps = _read_npz(p)
    elif suffix == ".csv":
        X, C, names, fps = _read_csv(p)
    elif suffix == ".json":
        X, C, names, fps = _read_json(p)
    else:
        raise JointsFileError(f"{p}: joints must be .npz, .npy, .csv or .json, not {p.suffix or 'no suffix'!r}")
    X, C = _check(p, X, C, names)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise JointsFileError(f"{p}: fps must be a positive number, got {fps}")
    if point_names is not None and names is not None:
        X, C, names = _reorder(p, X, C, names, point_names, num_joints)
    return JointsFile(X, C, names, fps)


def _read_npz(p: Path) -> tuple[Any, Any, tuple[str, ...] | None, float | None]:
    try:
        f = np.load(p, allow_pickle=False)
    except Exception as e:  # BadZipFile, EOFError, OSError, ValueError: all mean "not an npz"
        raise JointsFileError(f"{p}: not a readable .npz ({type(e).__name__}: {e})") from None
    try:
        with f:
            if "joints" not in f.files:
                raise JointsFileError(f"{p}: an .npz of joints needs the array 'joints' (T, P, 3); it has {f.files}")
            X = f["joints"]
            C = f["confidence"] if "confidence" in f.files else None
            key = "joint_names" if "joint_names" in f.files else "names" if "names" in f.files else None
            names = tuple(str(n) for n in f[key].reshape(-1)) if key else None
            fps = float(f["fps"].reshape(-1)[0]) if "fps" in f.files and f["fps"].size == 1 else None
    except JointsFileError:
        raise
    except Exception as e:
        raise JointsFileError(f"{p}: cannot read its arrays ({type(e).__name__}: {e})") from None
    return X, C, (names or None), fps


def _cell(text: str, p: Path, line: int, column: str) -> float:
    text = text.strip()
    if text == "" or text.lower() == "nan":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise JointsFileError(f"{p}, line {line}, column {column!r}: not a number: {text!r}") from None


def _read_csv(p: Path) -> tuple[Any, Any, tuple[str, ...], float | None]:
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise JointsFileError(f"{p}: cannot read ({e})") from None
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(text.splitlines())) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise JointsFileError(f"{p}: empty CSV (needs a header row: <point>_x, <point>_y, <point>_z, ...)")
    (_, header), body = rows[0], rows[1:]
    header = [h.strip() for h in header]
    names, cols, time_col = _csv_header(p, header, rows[0][0])
    has_conf = [n for n in names if "c" in cols[n]]
    if has_conf and len(has_conf) != len(names):
        raise JointsFileError(f"{p}: confidence columns for some points only (missing for "
                              f"{[n for n in names if 'c' not in cols[n]]})")
    if not body:
        raise JointsFileError(f"{p}: a header but no frames")
    X = np.full((len(body), len(names), 3), np.nan)
    C = np.ones((len(body), len(names))) if has_conf else None
    times = []
    for t, (line, row) in enumerate(body):
        if len(row) != len(header):
            raise JointsFileError(f"{p}, line {line}: {len(row)} cells, the header has {len(header)}")
        for k, n in enumerate(names):
            for a, axis in enumerate("xyz"):
                X[t, k, a] = _cell(row[cols[n][axis]], p, line, header[cols[n][axis]])
            if C is not None:
                C[t, k] = _cell(row[cols[n]["c"]], p, line, header[cols[n]["c"]])
        if time_col is not None:
            times.append(_cell(row[time_col], p, line, header[time_col]))
    if C is not None:
        C = np.where(np.isnan(C), 0.0, C)
    return X, C, tuple(names), _fps_of_times(times)


def _csv_header(p: Path, header: list[str], line: int) -> tuple[list[str], dict[str, dict[str, int]], int | None]:
    """The points named in the header (in order), each point's columns (``x``, ``y``, ``z``, ``c``
    confidence) and the time column."""
    names: list[str] = []
    cols: dict[str, dict[str, int]] = {}
    time_col = None
    for j, h in enumerate(header):
        low = h.lower()
        if low in ("frame", "fnum", "frame_index"):
            continue
        if low in ("time", "t", "seconds"):
            time_col = j
            continue
        if low.endswith(_IGNORED_SUFFIXES):
            continue
        for suf in ("_x", "_y", "_z", *_CONF_SUFFIXES):
            if low.endswith(suf) and len(h) > len(suf):
                name = h[: -len(suf)]
                if name not in cols:
                    cols[name] = {}
                    names.append(name)
                cols[name]["c" if suf in _CONF_SUFFIXES else suf[1]] = j
                break
        else:
            raise JointsFileError(f"{p}, line {line}: unknown column {h!r} (expected <point>_x, <point>_y, "
                                  "<point>_z, <point>_confidence, frame, time)")
    if not names:
        raise JointsFileError(f"{p}: no <point>_x/_y/_z columns in the header")
    for n in names:
        missing = [a for a in "xyz" if a not in cols[n]]
        if missing:
            raise JointsFileError(f"{p}: point {n!r} lacks the column(s) {', '.join(f'{n}_{a}' for a in missing)}")
    return names, cols, time_col


def _fps_of_times(times: Sequence[float]) -> float | None:
    if len(times) < 2 or not all(math.isfinite(t) for t in times):
        return None
    dt = np.diff(np.asarray(times))
    if dt.min() <= 0 or (dt.max() - dt.min()) > 1e-3 * dt.mean():
        return None
    return float(1.0 / dt.mean())


def _read_json(p: Path) -> tuple[Any, Any, tuple[str, ...] | None, float | None]:
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise JointsFileError(f"{p}: not readable JSON ({e})") from None
    if not isinstance(d, dict) or "joints" not in d:
        raise JointsFileError(f'{p}: a JSON joints file is an object with "joints" (T x P x 3; null = missing)')
    unknown = set(d) - {"joints", "confidence", "names", "fps"}
    if unknown:
        raise JointsFileError(f"{p}: unknown key(s) {sorted(unknown)} (joints, confidence, names, fps)")

    def array(v: Any, what: str, point: bool) -> np.ndarray:
        if not isinstance(v, list) or not v or not all(isinstance(f, list) for f in v):
            raise JointsFileError(f"{p}: {what!r} must be a non-empty list of frames")
        try:
            if point:
                return np.array([[[math.nan] * 3 if q is None else q for q in f] for f in v], dtype=np.float64)
            return np.array([[math.nan if c is None else c for c in f] for f in v], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise JointsFileError(f"{p}: {what!r} is not a regular array of numbers ({e})") from None

    X = array(d["joints"], "joints", True)
    C = array(d["confidence"], "confidence", False) if d.get("confidence") is not None else None
    if C is not None:
        C = np.where(np.isnan(C), 0.0, C)
    names = d.get("names")
    if names is not None and (not isinstance(names, list) or not all(isinstance(n, str) for n in names)):
        raise JointsFileError(f'{p}: "names" must be a list of strings')
    fps = d.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float))):
        raise JointsFileError(f'{p}: "fps" must be a number, got {fps!r}')
    return X, C, (tuple(names) if names is not None else None), (float(fps) if fps is not None else None)


def _check(p: Path, X: Any, C: Any, names: Sequence[str] | None) -> tuple[np.ndarray, np.ndarray | None]:
    X = np.asarray(X)
    if X.dtype.kind not in "fiu":
        raise JointsFileError(f"{p}: joints must be real numbers, got dtype {X.dtype}")
    X = X.astype(np.float64)
    if X.ndim == 2:
        X = X[None]
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[0] == 0 or X.shape[1] == 0:
        raise JointsFileError(f"{p}: joints must have shape (T, P, 3) with T, P >= 1, got {X.shape}")
    if np.isinf(X).any():
        t, k = np.argwhere(np.isinf(X).any(-1))[0]
        raise JointsFileError(f"{p}: infinite coordinate at frame {t}, point {k}")
    if np.isnan(X).all():
        raise JointsFileError(f"{p}: every coordinate is missing (NaN)")
    if names is not None and len(names) != X.shape[1]:
        raise JointsFileError(f"{p}: {len(names)} point names for {X.shape[1]} points")
    if C is not None:
        C = np.asarray(C)
        if C.dtype.kind not in "fiub":
            raise JointsFileError(f"{p}: confidence must be numbers, got dtype {C.dtype}")
        C = C.astype(np.float64)
        if C.shape != X.shape[:2]:
            raise JointsFileError(f"{p}: confidence must have shape {X.shape[:2]}, got {C.shape}")
        if not np.isfinite(C).all() or (C < 0).any() or (C > 1).any():
            raise JointsFileError(f"{p}: confidences must be finite numbers in [0, 1]")
    return X, C


def _reorder(p: Path, X: np.ndarray, C: np.ndarray | None, names: Sequence[str],
             points: Sequence[str | Sequence[str]], num_joints: int | None,
             ) -> tuple[np.ndarray, np.ndarray | None, tuple[str, ...]]:
    aliases = [(a,) if isinstance(a, str) else tuple(a) for a in points]
    where = {n: i for i, al in enumerate(aliases) for n in al}
    unknown = [n for n in names if n not in where]
    if unknown:
        raise JointsFileError(f"{p}: point(s) {unknown} are not the model's; its points are "
                              f"{[a[0] for a in aliases]}")
    idx = [where[n] for n in names]
    if len(set(idx)) != len(idx):
        raise JointsFileError(f"{p}: a point appears twice (names {list(names)})")
    nj = len(aliases) if num_joints is None else num_joints
    size = len(aliases) if max(idx) >= nj else nj
    if idx == list(range(size)):
        return X, C, tuple(names)
    out = np.full((X.shape[0], size, 3), np.nan)
    out[:, idx] = X
    conf = None
    if C is not None:
        conf = np.zeros((X.shape[0], size))
        conf[:, idx] = C
    return out, conf, tuple(a[0] for a in aliases[:size])
