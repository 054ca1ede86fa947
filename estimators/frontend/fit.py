"""The motion prior behind a frontend: a fitting callable for :func:`~estimators.frontend.evaluate.evaluate_frontends`.

:class:`PriorFit` wraps :func:`estimators.fitting.fit_to_joints` (public API only) as the end-to-end
fitting stage: ``fit(joints (N, P, 3), confidence (N, P)) -> (N, P, 3)``, camera space, metres. The
frontend's confidences are the fit's per-joint weights (``W = W1 * W2 * confidence``); confidences
below ``min_confidence`` remove the joint (weight 0), missing (NaN) joints are left out. Frames are
fitted segment by segment (``segments``: one label per frame, e.g. the source clip; frames of a
segment are consecutive in time), each segment as a sequence (``sequence=True``: every frame also
starts from its neighbours' best starts). A segment that cannot be fitted at all (no frame with
enough confident joints) is returned as NaN (missing), never as the frontend's own joints.

The point order must be the model's: its skeleton's joints, then its end sites (``names`` is checked
against :func:`model_point_names` when given).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from estimators.dog import DogModel


__all__ = ["PriorFit", "model_point_names", "segments_of"]


def model_point_names(model: DogModel) -> tuple[str, ...]:
    """Point names of a :class:`~estimators.dog.DogModel`: its joints, then its end sites
    (:attr:`skeleton.Skeleton.point_names`: ``<parent>Site``)."""
    return model.skeleton.point_names


def _legacy_end_sites(names: Sequence[str], points: Sequence[str], num_joints: int) -> tuple[str, ...]:
    """``names`` with end sites in the former ``<parent>_end`` form renamed as ``points`` names them."""
    out = list(names)
    for i in range(num_joints, min(len(out), len(points))):
        if out[i].endswith("_end") and points[i].startswith(out[i].removesuffix("_end")):
            out[i] = points[i]
    return tuple(out)


def segments_of(labels: Sequence[Any]) -> list[np.ndarray]:
    """Index arrays of the runs of equal consecutive ``labels`` (frames of one clip, in order)."""
    labels = list(labels)
    if not labels:
        return []
    cuts = [0] + [i for i in range(1, len(labels)) if labels[i] != labels[i - 1]] + [len(labels)]
    return [np.arange(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


class PriorFit:
    """Fit a trained motion prior to a frontend's joints, weighted by its confidences.

    Parameters
    ----------
    model : DogModel or path
        The trained prior (:meth:`estimators.dog.DogModel.load` is called on a path).
    segments : sequence (N,), optional
        One label per frame; runs of equal labels are fitted as one sequence. Default: every call's
        frames are one sequence.
    names : sequence of str (P,), optional
        The frontend's point names; checked against the model's joints then end sites.
    min_confidence : float
        Confidences below this become 0 (the joint is dropped from the fit).
    relative : bool
        Divide each frame's confidences by their mean over its kept joints, so that only their ratios
        weigh (a network's heatmap peaks are not probabilities: their overall size would otherwise act
        as a prior weight). The fit's weights of a frame then average 1, as those of an oracle.
    power : float
        Weights are ``confidence ** power`` (0: every kept joint weighs the same).
    sequence : bool
        Neighbour starts within a segment (``FitOptions.sequence``).
    progress : bool
    **options
        :class:`estimators.fitting.FitOptions` fields, e.g. ``rotation="full"``, ``sigma=(0.06, 0.06, 0.1)``,
        ``loss="huber"``, ``loss_scale=2``.

    Attributes
    ----------
    results : list of FitResult
        Of the last call, one per fitted segment.
    failed : list of int
        Segments (their position in the last call) that could not be fitted (returned as NaN).
    """

    def __init__(
        self,
        model: DogModel | str | os.PathLike[str],
        *,
        segments: Sequence[Any] | None = None,
        names: Sequence[str] | None = None,
        min_confidence: float = 0.0,
        relative: bool = False,
        power: float = 1.0,
        sequence: bool = True,
        progress: bool = False,
        **options: Any,
    ) -> None:
        from estimators.dog import DogModel
        from estimators.fitting import FitOptions

        self.model = model if isinstance(model, DogModel) else DogModel.load(model)
        unknown = set(options) - set(FitOptions.__dataclass_fields__)
        if unknown:
            raise ValueError(f"PriorFit: unknown fit options {sorted(unknown)}; see estimators.fitting.FitOptions")
        if "sequence" in options:
            raise ValueError("PriorFit: pass sequence= as its own argument")
        if not (np.isfinite(min_confidence) and min_confidence >= 0):
            raise ValueError(f"PriorFit: min_confidence must be finite and >= 0, got {min_confidence}")
        self.points = model_point_names(self.model)
        if names is not None:
            names = _legacy_end_sites(names, self.points, self.model.skeleton.num_joints)
        if names is not None and tuple(names) != self.points:
            bad = next((i for i, (a, b) in enumerate(zip(names, self.points, strict=False)) if a != b), min(len(names), len(self.points)))
            raise ValueError(
                f"PriorFit: the frontend's {len(names)} points are not the model's {len(self.points)} "
                f"(joints then end sites); first difference at point {bad}"
            )
        self.segments = None if segments is None else list(segments)
        if not (np.isfinite(power) and power >= 0):
            raise ValueError(f"PriorFit: power must be finite and >= 0, got {power}")
        self.min_confidence = float(min_confidence)
        self.relative = bool(relative)
        self.power = float(power)
        self.sequence = bool(sequence)
        self.progress = progress
        self.options = dict(options)
        self.results: list[Any] = []
        self.failed: list[int] = []

    def weights(self, joints: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """The confidences given to the fit ``(N, P)``: ``confidence ** power``, 0 below ``min_confidence`` and
        for missing joints, divided by the frame's mean over its kept joints when ``relative``."""
        c = np.asarray(confidence, dtype=np.float64)
        missing = np.isnan(np.asarray(joints, dtype=np.float64)).any(-1)
        keep = (c >= self.min_confidence) & ~missing & (c > 0)
        w = np.where(keep, np.where(keep, c, 1.0) ** self.power, 0.0)
        if self.relative:
            n = keep.sum(-1, keepdims=True)
            mean = w.sum(-1, keepdims=True) / np.maximum(n, 1)
            w = np.where(n > 0, w / np.where(mean > 0, mean, 1.0), 0.0)
        return w

    def __call__(self, joints: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """Fitted joints ``(N, P, 3)`` (camera space, metres) for ``joints (N, P, 3)``, ``confidence (N, P)``."""
        from estimators.fitting import fit_to_joints

        X = np.asarray(joints, dtype=np.float64)
        if X.ndim != 3 or X.shape[-1] != 3 or X.shape[1] != len(self.points):
            raise ValueError(f"PriorFit: joints must be (N, {len(self.points)}, 3), got {X.shape}")
        C = np.asarray(confidence, dtype=np.float64)
        if C.shape != X.shape[:2]:
            raise ValueError(f"PriorFit: confidence must be {X.shape[:2]}, got {C.shape}")
        if self.segments is None:
            segs = [np.arange(X.shape[0])]
        elif len(self.segments) != X.shape[0]:
            raise ValueError(f"PriorFit: {len(self.segments)} segment labels for {X.shape[0]} frames")
        else:
            segs = segments_of(self.segments)
        W = self.weights(X, C)
        X = np.where(np.isnan(X).any(-1, keepdims=True), np.nan, X)
        out = np.full_like(X, np.nan)
        self.results, self.failed = [], []
        for k, s in enumerate(segs):
            try:
                r = fit_to_joints(self.model, X[s], W[s], sequence=self.sequence and s.size > 1,
                                  progress=self.progress, **self.options)
            except ValueError as e:
                if "nothing to fit" not in str(e):
                    raise
                self.failed.append(k)
                continue
            self.results.append(r)
            out[s] = r.joints
        return out

    @classmethod
    def per_frontend(cls, model: DogModel | str | os.PathLike[str], options: Mapping[str, Mapping[str, Any]], **common: Any) -> dict[str, PriorFit]:
        """One :class:`PriorFit` per frontend name, sharing the loaded model: ``{name: PriorFit(model, **common, **options[name])}``."""
        from estimators.dog import DogModel

        model = model if isinstance(model, DogModel) else DogModel.load(model)
        return {name: cls(model, **{**common, **dict(opt)}) for name, opt in options.items()}
