"""The per-frame fit's temporal steps around the fit itself: its input over a clip's frames (``input_median``,
``completion``) and its answer moved onto the points network's targets (``point_refine``)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .fit_options import FitOptions

__all__ = ["check_per_frame_only", "completed_input", "point_refined"]

_PER_FRAME = ("temporal_filter", "completion", "input_median", "point_refine")


def check_per_frame_only(opt: FitOptions) -> None:
    """The whole-clip fit would ignore the per-frame paths' temporal options: an error names them."""
    per_frame = [k for k in _PER_FRAME if getattr(opt, k) > 0]
    if per_frame:
        raise ValueError(f"fit options {per_frame} belong to the per-frame fit; the whole-clip fit (sequence=True) "
                         "has its own temporal terms and sequence_options completion")


def completed_input(model: Any, X: np.ndarray, C: np.ndarray | None, opt: FitOptions
                    ) -> tuple[np.ndarray, np.ndarray | None, int, tuple[np.ndarray, np.ndarray | None, dict]]:
    """The per-frame fit's input over a clip's frames: with ``opt.input_median`` > 1 each point's running median
    (:func:`estimators.temporal_filter.median_over_time`), then with ``opt.completion`` > 0 its missing points
    from the model's completion network at that confidence (:func:`estimators.completion.complete_clip`).
    Returns the joints, confidences, the count of completed points and (joints, confidences, the completion
    network's cache of alignments) before the completion: what ``point_refine``'s networks read."""
    if opt.input_median > 1:
        from .temporal_filter import median_over_time

        X = median_over_time(X, opt.input_median)
    if opt.completion <= 0:
        return X, C, 0, (X, C, {})
    from .completion import complete_clip, completion

    if opt.sequence:
        raise ValueError("FitOptions.completion fills the per-frame fit's input; the whole-clip fit (sequence=True) "
                         "takes sequence_options completion")
    comp = completion(model)
    cache: dict = {}
    X2, C2, filled = complete_clip(model, X, C, opt.completion, opt, comp.fps if comp is not None else 30.0, cache)
    return X2, C2, filled, (X, C, cache)


def point_refined(model: Any, res: Any, seen: tuple[np.ndarray, np.ndarray | None, dict], X: np.ndarray,
                  opt: FitOptions, t_start: float) -> Any:
    """``res`` with ``opt.point_refine`` > 0: its pose moved onto the points network's targets
    (:func:`estimators.point_refine.refine_fit`; ``seen``: the input before the completion, ``X`` after it), the
    step's time in ``timings["point_refine"]``."""
    if opt.point_refine <= 0:
        return res
    from .point_refine import refine_fit

    t0 = time.perf_counter()
    out = refine_fit(model, res, seen[0], seen[1], opt, X if opt.completion > 0 else None, seen[2])
    out.timings["point_refine"] = time.perf_counter() - t0
    out.seconds = time.perf_counter() - t_start
    return out
