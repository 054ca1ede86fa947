"""End to end on synthetic renders: images -> frontend -> camera-space joints (-> fitting) -> errors.

:func:`evaluate_frontend` renders the frames of a :class:`~estimators.frontend.synthetic.SyntheticRGBD`
(e.g. every 20th frame of the MANN test clips) in seeded batches, runs any frontend of the protocol
on them and scores the camera-space joints against the rendered labels; a fitting callable, when
given, receives all predictions at once (frames in the pool's order, i.e. clip by clip, in time)
and its output is scored the same way.

Scores (millimetres): MPJPE in camera space over the joints the frontend gave (missing joints are
left out and counted), root-relative MPJPE (both poses moved so that their roots coincide), and the
mean error per joint.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from .protocol import Frontend
from .synthetic import SyntheticRGBD

__all__ = ["FrontendScores", "FrontendEvaluation", "score_joints", "evaluate_frontend", "evaluate_frontends", "synthetic_truth", "FitCallable"]

FitCallable = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``fit(joints (N, J, 3), confidence (N, J)) -> fitted joints (N, J, 3)``, camera space, metres."""


@dataclass(frozen=True)
class FrontendScores:
    """Errors of predicted joints against the truth, in millimetres.

    Attributes
    ----------
    mpjpe_mm : float
        Mean per-joint position error over the predicted (finite) joints.
    root_relative_mm : float
        The same after moving both poses so that their roots coincide (frames with a root).
    median_mm : float
    per_joint_mm : array (J,)
    missing_fraction : float
        Share of joints not predicted (NaN).
    num_frames : int
    """

    mpjpe_mm: float
    root_relative_mm: float
    median_mm: float
    per_joint_mm: np.ndarray
    missing_fraction: float
    num_frames: int


def score_joints(pred: np.ndarray, truth: np.ndarray, *, root: int = 0) -> FrontendScores:
    """Score predictions ``(N, J, 3)`` against the truth ``(N, J, 3)`` (metres); NaN predictions are missing."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if pred.shape != truth.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"score_joints: pred and truth must both be (N, J, 3), got {pred.shape}, {truth.shape}")
    if not np.isfinite(truth).all():
        raise ValueError("score_joints: the truth has non-finite values")
    ok = np.isfinite(pred).all(-1)
    if not ok.any():
        raise ValueError("score_joints: no finite predicted joint")
    err = np.linalg.norm(np.where(ok[..., None], pred, 0.0) - truth, axis=-1)
    rel_p = pred - pred[:, root : root + 1]
    rel_t = truth - truth[:, root : root + 1]
    rel_ok = ok & ok[:, root : root + 1]
    rel = np.linalg.norm(np.where(rel_ok[..., None], rel_p, 0.0) - rel_t, axis=-1)
    with np.errstate(invalid="ignore"):
        per_joint = np.where(ok.any(0), (err * ok).sum(0) / np.maximum(ok.sum(0), 1), np.nan)
    return FrontendScores(
        mpjpe_mm=float(1000 * err[ok].mean()),
        root_relative_mm=float(1000 * rel[rel_ok].mean()) if rel_ok.any() else float("nan"),
        median_mm=float(1000 * np.median(err[ok])),
        per_joint_mm=1000 * per_joint,
        missing_fraction=float(1 - ok.mean()),
        num_frames=int(pred.shape[0]),
    )


@dataclass(frozen=True)
class FrontendEvaluation:
    """Predictions, truth and scores of an end-to-end run.

    Attributes
    ----------
    joints, confidence : arrays (N, J, 3), (N, J)
        The frontend's camera-space output.
    truth : array (N, J, 3)
        Rendered labels.
    scores : FrontendScores
        Of the frontend's raw output.
    fitted : array (N, J, 3) or None
    fitted_scores : FrontendScores or None
    """

    joints: np.ndarray
    confidence: np.ndarray
    truth: np.ndarray
    scores: FrontendScores
    fitted: np.ndarray | None = None
    fitted_scores: FrontendScores | None = None


def _batches(pose_index: np.ndarray, batch_size: int) -> list[np.ndarray]:
    return [np.arange(s, min(s + batch_size, pose_index.size)) for s in range(0, pose_index.size, batch_size)]


def synthetic_truth(data: SyntheticRGBD, pose_index: np.ndarray, *, seed: int = 0, batch_size: int = 16) -> np.ndarray:
    """The labels ``(N, J, 3)`` that :func:`evaluate_frontend` renders with the same arguments (no rendering)."""
    pose_index = np.asarray(pose_index, dtype=np.int64)
    return np.concatenate(
        [data.label_joints(pose_index=pose_index[b], seed=[seed, i]) for i, b in enumerate(_batches(pose_index, batch_size))]
    )


def evaluate_frontends(
    frontends: Mapping[str, Frontend],
    data: SyntheticRGBD,
    pose_index: np.ndarray | None = None,
    *,
    seed: int = 0,
    batch_size: int = 16,
    fit: FitCallable | Mapping[str, FitCallable] | None = None,
    progress: bool = False,
) -> dict[str, FrontendEvaluation]:
    """Render once, then predict, (fit) and score with every frontend of ``frontends``.

    Parameters
    ----------
    frontends : mapping of name -> Frontend
        Each receives each batch with ``frames=`` the batch's positions in ``pose_index``.
    data : SyntheticRGBD
        Test poses and view sampling.
    pose_index : array (N,), optional
        Pool frames to render (default: all of them, in order).
    seed : int
        Batch i is rendered with the seed ``(seed, i)``.
    fit : callable or mapping of name -> callable, optional
        ``fit(joints (N, J, 3), confidence (N, J)) -> (N, J, 3)``, applied to every frontend's output
        (a mapping: to the frontends it names, each with its own callable; the others are not fitted).
    """
    if not frontends:
        raise ValueError("evaluate_frontends: no frontends given")
    if isinstance(fit, Mapping):
        unknown = set(fit) - set(frontends)
        if unknown:
            raise ValueError(f"evaluate_frontends: fit names unknown frontends {sorted(unknown)}")
        fits = dict(fit)
    else:
        fits = {name: fit for name in frontends} if fit is not None else {}
    if pose_index is None:
        pose_index = np.arange(data.pool.num_frames)
    pose_index = np.asarray(pose_index, dtype=np.int64)
    joints: dict[str, list[np.ndarray]] = {k: [] for k in frontends}
    conf: dict[str, list[np.ndarray]] = {k: [] for k in frontends}
    truth = []
    batches = _batches(pose_index, batch_size)
    for i, b in enumerate(tqdm(batches, disable=not progress, desc="evaluate frontend", unit="batch")):
        frames = data.render(pose_index=pose_index[b], seed=[seed, i])
        truth.append(frames.joints)
        for name, frontend in frontends.items():
            out = frontend.predict(frames.rgbd, frames.mask, data.camera, frames=b)
            joints[name].append(out.joints)
            conf[name].append(out.confidence)
    t = np.concatenate(truth)
    results = {}
    for name in frontends:
        j, c = np.concatenate(joints[name]), np.concatenate(conf[name])
        scores = score_joints(j, t)
        if fits.get(name) is None:
            results[name] = FrontendEvaluation(j, c, t, scores)
            continue
        fitted = np.asarray(fits[name](j, c), dtype=np.float64)
        if fitted.shape != t.shape:
            raise ValueError(f"evaluate_frontends: fit returned shape {fitted.shape}, expected {t.shape}")
        results[name] = FrontendEvaluation(j, c, t, scores, fitted, score_joints(fitted, t))
    return results


def evaluate_frontend(
    frontend: Frontend,
    data: SyntheticRGBD,
    pose_index: np.ndarray | None = None,
    *,
    seed: int = 0,
    batch_size: int = 16,
    fit: FitCallable | None = None,
    progress: bool = False,
) -> FrontendEvaluation:
    """:func:`evaluate_frontends` with one frontend."""
    return evaluate_frontends(
        {"frontend": frontend}, data, pose_index, seed=seed, batch_size=batch_size, fit=fit, progress=progress
    )["frontend"]
