"""Pose metrics in millimetres (docs/evaluation.md).

All functions take predictions and ground truth ``(T, P, 3)`` in metres and return millimetres (or
fractions for PCK). Masks ``(T, P)`` select the points that count; NaN predictions are not allowed where
the mask is true.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from skeleton import Skeleton

__all__ = ["joint_errors", "mpjpe", "pa_mpjpe", "procrustes_align", "pck", "bone_length_error", "score_frames",
           "format_metric_rows"]


def _arrays(pred: Any, truth: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(truth, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"pred and truth must both be (T, P, 3), got {p.shape} and {g.shape}")
    return p, g


def joint_errors(pred: Any, truth: Any) -> np.ndarray:
    """``(T, P)`` Euclidean errors in mm."""
    p, g = _arrays(pred, truth)
    return np.linalg.norm(p - g, axis=-1) * 1000.0


def _masked_mean(e: np.ndarray, mask: Any) -> float:
    m = np.ones(e.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != e.shape:
        raise ValueError(f"mask must have shape {e.shape}, got {m.shape}")
    if not m.any():
        return float("nan")
    v = e[m]
    if not np.isfinite(v).all():
        raise ValueError("predictions are not finite where the mask selects them")
    return float(v.mean())


def mpjpe(pred: Any, truth: Any, mask: Any = None) -> float:
    """Mean per-joint position error (mm) over the masked points."""
    return _masked_mean(joint_errors(pred, truth), mask)


def procrustes_align(pred: Any, truth: Any, mask: Any = None, scale: bool = True) -> np.ndarray:
    """``pred`` aligned per frame to ``truth`` by a similarity (rotation, translation, scale) fitted on the
    masked points (``(T, P, 3)``)."""
    p, g = _arrays(pred, truth)
    m = np.ones(p.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    out = np.empty_like(p)
    for t in range(p.shape[0]):
        sel = m[t]
        if sel.sum() < 3:
            out[t] = p[t]
            continue
        a, b = p[t, sel], g[t, sel]
        a0, b0 = a.mean(0), b.mean(0)
        A, Bc = a - a0, b - b0
        U, S, Vt = np.linalg.svd(A.T @ Bc)
        d = np.sign(np.linalg.det(U @ Vt))
        D = np.diag([1.0, 1.0, d])
        R = (U @ D @ Vt).T
        s = (S * np.diag(D)).sum() / max((A * A).sum(), 1e-300) if scale else 1.0
        out[t] = s * (p[t] - a0) @ R.T + b0
    return out


def pa_mpjpe(pred: Any, truth: Any, mask: Any = None) -> float:
    """MPJPE (mm) after a per-frame Procrustes alignment (with scale) on the masked points."""
    return mpjpe(procrustes_align(pred, truth, mask), truth, mask)


def pck(pred: Any, truth: Any, threshold_mm: float, mask: Any = None) -> float:
    """Share of masked points within ``threshold_mm`` of the truth."""
    e = joint_errors(pred, truth)
    m = np.ones(e.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if not m.any():
        return float("nan")
    return float((e[m] <= threshold_mm).mean())


def bone_length_error(pred: Any, sk: Skeleton, mask: Any = None) -> float:
    """Mean absolute error (mm) of the bone lengths of ``pred`` ``(T, P, 3)`` against the skeleton's, over
    bones of positive length whose two ends are both masked in."""
    p = np.asarray(pred, dtype=np.float64)
    P = p.shape[1]
    parents = np.concatenate([[-1], sk.parents[1:], sk.end_site_parents])[:P]
    L = np.concatenate([sk.bone_lengths(), sk.end_site_lengths()])[:P]
    child = np.flatnonzero((parents >= 0) & (L > 0))
    m = np.ones(p.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    both = m[:, child] & m[:, parents[child]]
    LN = np.linalg.norm(p[:, child] - p[:, parents[child]], axis=-1)
    err = np.abs(LN - L[child]) * 1000.0
    return float(err[both].mean()) if both.any() else float("nan")


def score_frames(pred: Any, truth: Any, *, visible: Any, occluded: Any, parts: Sequence[str] | np.ndarray,
                 skeleton: Skeleton, pred_valid: Any = None) -> dict[str, Any]:
    """The protocol's metrics of one set of frames.

    Parameters
    ----------
    pred, truth
        ``(T, P, 3)`` metres, the same camera space.
    visible, occluded
        ``(T, P)`` bool masks of the input's visible and occluded points.
    parts
        ``(P,)`` part name of every point (per-part MPJPE).
    skeleton
        The true skeleton (bone-length error).
    pred_valid
        ``(T, P)`` where the prediction exists (default all; the raw input lacks occluded points).

    Returns
    -------
    dict
        ``mpjpe``, ``mpjpe_visible``, ``mpjpe_occluded``, ``pa_mpjpe``, ``pck50``, ``pck100``,
        ``bone_error`` (mm; PCK as fractions), ``parts`` {part: mpjpe}; None where nothing counts.
    """
    p, g = _arrays(pred, truth)
    vis = np.asarray(visible, dtype=bool)
    occ = np.asarray(occluded, dtype=bool)
    valid = np.ones(vis.shape, dtype=bool) if pred_valid is None else np.asarray(pred_valid, dtype=bool)
    allm = valid
    e = joint_errors(np.where(valid[..., None], p, 0.0), g)

    def mean(m: np.ndarray) -> float | None:
        m = m & valid
        return float(e[m].mean()) if m.any() else None

    whole = bool(valid.all())
    out: dict[str, Any] = {
        "mpjpe": mean(allm) if whole else None,
        "mpjpe_visible": mean(vis),
        "mpjpe_occluded": mean(occ) if whole else None,
        "pa_mpjpe": pa_mpjpe(np.where(valid[..., None], p, 0.0), g, allm) if whole else
        pa_mpjpe(np.where(valid[..., None], p, 0.0), g, vis & valid),
        "pck50": float((e[allm] <= 50.0).mean()) if allm.any() else None,
        "pck100": float((e[allm] <= 100.0).mean()) if allm.any() else None,
        "bone_error": bone_length_error(np.where(valid[..., None], p, np.nan), skeleton, valid),
        "frames": int(p.shape[0]),
        "points": int(allm.sum()),
    }
    pp = np.asarray(parts, dtype=object)
    out["parts"] = {str(k): mean(np.broadcast_to(pp == k, e.shape)) for k in dict.fromkeys(pp.tolist()) if k}
    return out


def format_metric_rows(methods: Mapping[str, Mapping[str, Any]], cols: Sequence[tuple[str, str]], *,
                       name_width: int, width: int, fps_spread: bool = True) -> list[str]:
    """Header, rule and one row per method of a results table: each metric's mean +- its std over seeds
    (``m["spread"][key]["std_seeds"]``), PCK in %, ``-`` where a method has no value; ``fps`` with its
    spread or (``fps_spread=False``) alone. Shared by the per-frame and the sequence protocol's tables."""
    num = width - 6
    head = f"{'method':<{name_width}}" + "".join(f"{label:>{width}}" for _, label in cols)
    lines = [head, "-" * len(head)]
    for name, m in methods.items():
        row = f"{name:<{name_width}}"
        for k, _ in cols:
            v = m.get(k)
            sd = m.get("spread", {}).get(k, {}).get("std_seeds", 0.0)
            if v is None:
                row += f"{'-':>{width}}"
            elif k == "fps":
                row += f"{v:>{num}.1f}+-{sd:<4.0f}" if fps_spread else f"{v:>{width}.1f}"
            elif k.startswith("pck"):
                row += f"{100 * v:>{num}.1f}+-{100 * sd:<4.1f}"
            else:
                row += f"{v:>{num}.1f}+-{sd:<4.1f}"
        lines.append(row)
    return lines
