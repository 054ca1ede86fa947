"""The motion prior's error in the points (a covariance), measured on clips the prior never saw.

:class:`ModelErrorCovariance` (formerly ``ModelError``: it is a covariance, not an exception) holds the
second moments; :func:`estimate_model_error` measures them for one model on held-out motions and
:func:`leave_clips_out_model_error` over fold models trained without some training clips (the default
way; :func:`leave_clips_out_folds` makes the folds).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm.auto import tqdm

from .._files import jsonable, savez_atomic

if TYPE_CHECKING:
    from skeleton import Motion

    from ..dog import DogModel


__all__ = ["ModelErrorCovariance", "estimate_model_error", "leave_clips_out_model_error", "leave_clips_out_folds",
           "leave_clips_out_splits", "train_model_error"]

#: Format tag of :meth:`ModelErrorCovariance.to_header` (the model file's ``"estimators.model_error"`` key).
HEADER_FORMAT = "estimators.model_error/1"


@dataclass(frozen=True, eq=False)
class ModelErrorCovariance:
    """The motion prior's error in the points, for the pose posterior's ``model_error``.

    Measure it with :func:`leave_clips_out_model_error` (the default everywhere: whole training clips left
    out of a second model's training, so that the error is the one on *unseen* clips) or, for one model
    and clips it was not trained on, :func:`estimate_model_error`.

    Attributes
    ----------
    covariance : (3P, 3P)
        Second moment ``E[r r^T]`` (m^2) of the residual ``r`` = true points - best fit of the prior, in the
        model's frame (the fit's rotation removed), points flattened ``(x0, y0, z0, x1, ...)``, all points
        seen.
    occluded : (P, 3, 3) or None
        Second moment of the residual of each point when its body part is hidden from the fit (NaN for
        points never hidden); used, with no correlation to other points, for unseen points of a frame whose
        unseen set is none of ``hidden_points``.
    hidden : (G, 3P, 3P) or None
        Second moment of the residual of **all** points (hidden and seen, jointly) of fits with occlusion
        group ``g`` hidden: the pose posterior uses it for a frame whose unseen points are exactly
        ``hidden_points[g]`` (the seen points of such a fit are also worse than with everything seen).
    hidden_points : (G, P) bool or None
        The points of every occlusion group.
    info : dict
        How it was measured (frames, clips, fit options, RMS per point in mm, counts for pooling).
    """

    covariance: np.ndarray
    occluded: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    hidden: np.ndarray | None = None
    hidden_points: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.covariance)
        if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] % 3:
            raise ValueError(f"ModelErrorCovariance.covariance must be (3P, 3P), got {c.shape}")
        if (self.hidden is None) != (self.hidden_points is None):
            raise ValueError("ModelErrorCovariance.hidden and hidden_points go together")
        if self.hidden is not None:
            P = c.shape[0] // 3
            h, hp = np.asarray(self.hidden), np.asarray(self.hidden_points)
            if h.ndim != 3 or h.shape[1:] != c.shape or hp.shape != (h.shape[0], P) or hp.dtype != bool:
                raise ValueError(f"ModelErrorCovariance.hidden must be (G, {3 * P}, {3 * P}) and hidden_points (G, {P}) "
                                 f"bool, got {h.shape} and {hp.shape} {hp.dtype}")

    @property
    def num_points(self) -> int:
        return int(self.covariance.shape[0] // 3)

    @property
    def point_rms(self) -> np.ndarray:
        """``(P,)`` RMS residual of every point (m)."""
        d = np.diagonal(self.covariance).reshape(-1, 3).sum(-1)
        return np.sqrt(np.clip(d, 0.0, None))

    def save(self, path: str | os.PathLike[str]) -> None:
        """``.npz`` with the covariances and the info (JSON), written atomically."""
        import json

        extra: dict[str, np.ndarray] = {}
        if self.occluded is not None:
            extra["occluded"] = self.occluded
        if self.hidden is not None:
            extra["hidden"], extra["hidden_points"] = self.hidden, np.asarray(self.hidden_points)
        extra["covariance"], extra["info"] = self.covariance, np.array(json.dumps(jsonable(self.info)))
        savez_atomic(path, extra)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ModelErrorCovariance:
        import json

        with np.load(path, allow_pickle=False) as f:
            occ = np.asarray(f["occluded"], dtype=np.float64) if "occluded" in f.files else None
            hid = np.asarray(f["hidden"], dtype=np.float64) if "hidden" in f.files else None
            hp = np.asarray(f["hidden_points"], dtype=bool) if "hidden_points" in f.files else None
            return cls(np.asarray(f["covariance"], dtype=np.float64), occ, json.loads(str(f["info"])), hid, hp)

    def to_header(self) -> str:
        """The measurement as one JSON string (arrays as base64 float64 with a SHA-256 each), for a model
        file's header (:meth:`estimators.dog.DogModel.save`); :meth:`from_header` reads it back."""
        import base64
        import hashlib
        import json

        arrays: dict[str, Any] = {}
        for name in ("covariance", "occluded", "hidden", "hidden_points"):
            a = getattr(self, name)
            if a is None:
                continue
            b = np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes()
            arrays[name] = {"shape": list(np.shape(a)), "sha256": hashlib.sha256(b).hexdigest(),
                            "data": base64.b64encode(b).decode("ascii")}
        return json.dumps({"format": HEADER_FORMAT, "arrays": arrays, "info": jsonable(self.info)})

    @classmethod
    def from_header(cls, text: str, num_points: int | None = None) -> ModelErrorCovariance:
        """Read :meth:`to_header`'s string; ``ValueError`` naming the part on any inconsistency (format,
        checksum, shape, non-finite or non-symmetric covariance, ``num_points`` other than the model's)."""
        import base64
        import binascii
        import hashlib
        import json

        try:
            d = json.loads(text)
            if not isinstance(d, dict) or d.get("format") != HEADER_FORMAT:
                raise ValueError(f"format {d.get('format') if isinstance(d, dict) else d!r}, expected {HEADER_FORMAT}")
            arrays = {}
            for name, a in dict(d["arrays"]).items():
                b = base64.b64decode(a["data"], validate=True)
                if hashlib.sha256(b).hexdigest() != a["sha256"]:
                    raise ValueError(f"{name}: checksum mismatch")
                shape = tuple(int(n) for n in a["shape"])
                if int(np.prod(shape)) * 8 != len(b):
                    raise ValueError(f"{name}: {len(b)} bytes for shape {shape}")
                arrays[name] = np.frombuffer(b, dtype=np.float64).reshape(shape).copy()
            cov = arrays["covariance"]
            info = dict(d.get("info", {}))
        except (KeyError, TypeError, AttributeError, json.JSONDecodeError, binascii.Error) as e:
            raise ValueError(f"model error header: {type(e).__name__}: {e}") from None
        except ValueError as e:
            raise ValueError(f"model error header: {e}") from None
        if cov.ndim != 2 or not np.isfinite(cov).all() or not np.allclose(cov, cov.T, rtol=0, atol=1e-12):
            raise ValueError(f"model error header: the covariance {cov.shape} is not a finite symmetric matrix")
        if num_points is not None and cov.shape != (3 * num_points, 3 * num_points):
            raise ValueError(f"model error header: covariance {cov.shape} for a model of {num_points} points "
                             f"({3 * num_points} x {3 * num_points} expected)")
        if "hidden" in arrays and not np.isfinite(arrays["hidden"]).all():
            raise ValueError("model error header: hidden contains NaN or inf")
        hp = arrays.get("hidden_points")
        if hp is not None:
            if not np.isin(hp, (0.0, 1.0)).all():
                raise ValueError("model error header: hidden_points is not boolean")
            hp = hp.astype(bool)
        return cls(cov, arrays.get("occluded"), info, arrays.get("hidden"), hp)

    @classmethod
    def pool(cls, errors: Sequence[ModelErrorCovariance]) -> ModelErrorCovariance:
        """Pool measurements (e.g. the folds of :func:`leave_clips_out_model_error`): every second moment is
        averaged weighted by the frames (points, for ``occluded``) it was measured on."""
        errors = list(errors)
        if not errors:
            raise ValueError("no model errors to pool")
        P = errors[0].num_points
        if any(e.num_points != P for e in errors):
            raise ValueError(f"model errors of different point counts: {[e.num_points for e in errors]}")
        n = np.array([float(e.info.get("frames", 0)) for e in errors])
        if not (n > 0).all():
            raise ValueError("every pooled ModelErrorCovariance needs info['frames'] > 0")
        cov = sum(w * e.covariance for w, e in zip(n, errors, strict=True)) / n.sum()
        info: dict[str, Any] = {"pooled": [e.info for e in errors], "frames": int(n.sum()),
                                "clips": sorted({c for e in errors for c in e.info.get("clips", [])}),
                                "point_rms_mm": (np.sqrt(np.diagonal(cov).reshape(P, 3).sum(-1)) * 1000).tolist(),
                                "mean_error_mm": float((n * [e.info.get("mean_error_mm", np.nan) for e in errors]
                                                        ).sum() / n.sum())}
        occ = None
        if all(e.occluded is not None and "counts" in e.info.get("occluded", {}) for e in errors):
            num = np.zeros((P, 3, 3))
            cnt = np.zeros(P)
            for e in errors:
                assert e.occluded is not None
                c = np.asarray(e.info["occluded"]["counts"], dtype=np.float64)
                ok = c > 0
                num[ok] += c[ok, None, None] * e.occluded[ok]
                cnt += c
            occ = np.full((P, 3, 3), np.nan)
            occ[cnt > 0] = num[cnt > 0] / cnt[cnt > 0, None, None]
            pts = np.array([e.info["occluded"]["points"] for e in errors], dtype=np.float64)
            info["occluded"] = {"groups": errors[0].info["occluded"]["groups"], "points": int(pts.sum()),
                                "counts": cnt.astype(int).tolist(),
                                "mean_error_mm": float((pts * [e.info["occluded"]["mean_error_mm"] for e in errors]
                                                        ).sum() / pts.sum()),
                                "point_rms_mm": [None if not np.isfinite(o).all() else float(np.sqrt(np.trace(o)) * 1000)
                                                 for o in occ]}
        hid = hp = None
        hidden = [e.hidden for e in errors if e.hidden is not None]
        if len(hidden) == len(errors):
            hp = np.asarray(errors[0].hidden_points)
            if any(not np.array_equal(np.asarray(e.hidden_points), hp) for e in errors):
                raise ValueError("pooled model errors must share their occlusion groups")
            m = np.array([e.info["hidden_frames"] for e in errors], dtype=np.float64)  # (F, G)
            hid = np.einsum("fg,fgij->gij", m, np.stack(hidden)) / m.sum(0)[:, None, None]
            info["hidden_frames"] = m.sum(0).astype(int).tolist()
            info["hidden_seen_rms_mm"] = _seen_rms_mm(hid, hp)
            info["clean_seen_rms_mm"] = _seen_rms_mm(np.broadcast_to(cov, hid.shape), hp)
        return cls(cov, occ, info, hid, hp)


def _seen_rms_mm(hidden: np.ndarray, hidden_points: np.ndarray) -> list[float]:
    """Per group ``g``: RMS residual (mm) in ``hidden[g]`` of the points outside ``hidden_points[g]``."""
    out = []
    for h, hp in zip(hidden, hidden_points, strict=True):
        d = np.diagonal(h).reshape(-1, 3).sum(-1)
        out.append(float(np.sqrt(d[~hp].mean()) * 1000))
    return out


def estimate_model_error(model: DogModel, motions: Sequence[Motion], *, include_end_sites: bool = True,
                         free: str = "all", sigma: Any = (0.02, 0.02, 0.04),
                         occlusion_groups: Sequence[Sequence[str]] | None = None, parts: Mapping[str, Any] | None = None,
                         allow_training_clips: bool = False, progress: bool = False,
                         **fit_options: Any) -> ModelErrorCovariance:
    """Measure the prior's error in the points on motions it was **not** trained on.

    Every frame's true points (forward kinematics, world frame) are fitted without noise by
    :func:`estimators.fitting.fit_to_joints` (``loss="squared"``, ``free``, ``sigma``); the residuals
    ``truth - fit``, rotated into the model frame by the fit's rotation, give the second moment
    :attr:`ModelErrorCovariance.covariance`. With ``occlusion_groups`` (default: each of the four legs), every frame
    is fitted a second time with one group hidden (the groups in turn): the hidden points' residuals give
    :attr:`ModelErrorCovariance.occluded`, all points' residuals of the frames hiding group ``g`` give
    :attr:`ModelErrorCovariance.hidden` ``[g]``.

    The motions should be whole clips the model never saw (:func:`leave_clips_out_model_error` does that
    for the model under test): frames between the training frames of a training clip are much easier than
    a new clip, and give an over-confident posterior. Motions whose name is one of the model's training
    clips (``model.info["clips"]``) are refused unless ``allow_training_clips``.

    Parameters
    ----------
    model
        An :class:`estimators.dog.DogModel`.
    motions
        :class:`skeleton.Motion` s (frames the model was not trained on).
    include_end_sites
        Points = joints then end sites (as the observations will be), or joints only.
    occlusion_groups, parts
        Groups of part names hidden in turn (``()``: no second pass), and the part partition of the
        skeleton's joints (default the model's layout parts; end sites follow their joint).
    allow_training_clips
        Accept frames of the model's own training clips (held-out frames inside them).
    """
    from ..fitting import fit_to_joints
    from ..simulate import LEGS, point_parts

    if not motions:
        raise ValueError("no motions to measure the model error on")
    trained = set(getattr(model, "info", {}).get("clips", []) or [])
    seen = sorted({str(getattr(m, "name", "")) for m in motions} & trained)
    if seen and not allow_training_clips:
        raise ValueError(f"the model was trained on (frames of) the clips {seen}: measure its error on clips it "
                         f"never saw (leave_clips_out_model_error), or pass allow_training_clips=True")
    truth = np.concatenate([np.asarray(m.positions(include_end_sites=include_end_sites), dtype=np.float64)
                            for m in motions])
    N, P = truth.shape[:2]
    if N < 3 * P:
        raise ValueError(f"{N} frames cannot give a full-rank {3 * P} x {3 * P} covariance: use at least "
                         f"{3 * P} frames")
    opts = {"free": free, "loss": "squared", "sigma": tuple(np.broadcast_to(np.asarray(sigma, float), (3,))),
            **fit_options}
    fit = fit_to_joints(model, truth, progress=progress, **opts)
    r = np.einsum("tji,tpj->tpi", fit.rotation, truth - fit.joints)  # R^T (truth - fit), model frame
    flat = r.reshape(N, 3 * P)
    cov = flat.T @ flat / N
    info: dict[str, Any] = {
        "frames": int(N), "clips": sorted({str(getattr(m, "name", "")) for m in motions}),
        "training_clips_used": seen,
        "fit_options": {k: v for k, v in opts.items() if isinstance(v, (str, int, float, bool, tuple))},
        "point_rms_mm": (np.sqrt(np.diagonal(cov).reshape(P, 3).sum(-1)) * 1000).tolist(),
        "mean_error_mm": float(np.linalg.norm(r, axis=-1).mean() * 1000)}
    groups = [tuple(g) for g in (occlusion_groups if occlusion_groups is not None else [(leg,) for leg in LEGS])]
    occ_cov = hid = hp = None
    if groups:
        sk = model.skeleton
        pp = point_parts(dict(parts) if parts is not None else dict(model.layout.parts), sk.names,
                         sk.end_site_parents.tolist() if P > sk.num_joints else [])
        hp = np.stack([np.isin(pp, g) for g in groups])  # (G, P)
        if not hp.any(1).all():
            raise ValueError(f"occlusion groups {[g for g, h in zip(groups, hp, strict=True) if not h.any()]} "
                             f"name no points of the skeleton")
        gid = np.arange(N) % len(groups)
        hide = hp[gid]  # (N, P)
        Xh = np.where(hide[..., None], np.nan, truth)
        fit2 = fit_to_joints(model, Xh, np.where(hide, 0.0, 1.0), progress=progress, **opts)
        r2 = np.einsum("tji,tpj->tpi", fit2.rotation, truth - fit2.joints)
        occ_cov = np.full((P, 3, 3), np.nan)
        counts = hide.sum(0)
        for j in range(P):
            sel = hide[:, j]
            if sel.sum() >= 3:
                occ_cov[j] = r2[sel, j].T @ r2[sel, j] / sel.sum()
        flat2 = r2.reshape(N, 3 * P)
        hid = np.stack([flat2[gid == g].T @ flat2[gid == g] / max(1, int((gid == g).sum()))
                        for g in range(len(groups))])
        e = np.linalg.norm(r2, axis=-1)[hide]
        info["occluded"] = {"groups": [list(g) for g in groups], "points": int(hide.sum()),
                            "counts": np.where(counts >= 3, counts, 0).astype(int).tolist(),
                            "mean_error_mm": float(e.mean() * 1000),
                            "point_rms_mm": [None if not np.isfinite(c).all() else float(np.sqrt(np.trace(c)) * 1000)
                                             for c in occ_cov]}
        info["hidden_frames"] = np.bincount(gid, minlength=len(groups)).tolist()
        info["hidden_seen_rms_mm"] = _seen_rms_mm(hid, hp)
        info["clean_seen_rms_mm"] = _seen_rms_mm(np.broadcast_to(cov, hid.shape), hp)
    return ModelErrorCovariance(cov, occ_cov, info, hid, hp)


def leave_clips_out_model_error(folds: Sequence[tuple[Any, Sequence[Any]]], *, progress: bool = False,
                                **options: Any) -> ModelErrorCovariance:
    """The prior's error on **unseen clips**, measured by leaving whole training clips out (cross-validation).

    Each fold is ``(model_k, clips_k)``: a model trained the same way as the model under test but without
    the training clips ``clips_k``, and those clips (e.g. every 10th frame). Each fold's model is fitted to
    its own left-out clips (:func:`estimate_model_error`; a clip the fold's model was trained on is refused),
    and the second moments of all folds are pooled (:meth:`ModelErrorCovariance.pool`). With ``K`` folds over all the
    training clips every training clip is scored once, by a model that never saw it; the test clips are not
    used. A fold model sees ``(K-1)/K`` of the clips, so the error is, if anything, a little pessimistic
    for the model under test.

    Parameters
    ----------
    folds
        ``[(model, motions), ...]``: :class:`estimators.dog.DogModel` (or a path) and the clips it left out.
    options
        Passed to :func:`estimate_model_error` (``sigma``, ``free``, ``occlusion_groups``, ...).
    """
    from ..dog import DogModel

    if not folds:
        raise ValueError("leave_clips_out_model_error needs at least one (model, clips) fold")
    if options.get("allow_training_clips"):
        raise ValueError("leave_clips_out_model_error never scores a model on its own training clips")
    errs = []
    for k, (m, motions) in enumerate(tqdm(folds, desc="model-error folds", disable=not progress, leave=False)):
        model = m if isinstance(m, DogModel) else DogModel.load(m)
        if not motions:
            raise ValueError(f"fold {k} has no left-out clips")
        errs.append(estimate_model_error(model, motions, progress=progress, **options))
    out = ModelErrorCovariance.pool(errs)
    out.info["method"] = f"leave-clips-out, {len(errs)} fold(s)"
    return out


def leave_clips_out_folds(fold_models: Sequence[Any], clips: Sequence[Any], *, every: int = 10
                          ) -> list[tuple[Any, list[Any]]]:
    """Pair each fold model with the clips it left out, for :func:`leave_clips_out_model_error`.

    Parameters
    ----------
    fold_models
        :class:`estimators.dog.DogModel` s (or paths), each trained like the model under test on a subset
        of the training clips; its training clips are read from ``model.info["clips"]``.
    clips
        The training clips (:class:`skeleton.Motion`, named as in the models' info); a fold model is scored
        on those it was not trained on, every ``every``-th frame.

    Returns
    -------
    list of (DogModel, list of Motion)
    """
    from ..dog import DogModel

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    folds = []
    for k, m in enumerate(fold_models):
        model = m if isinstance(m, DogModel) else DogModel.load(m)
        trained = set(model.info.get("clips", []) or [])
        if not trained:
            raise ValueError(f"fold model {k} ({m if not isinstance(m, DogModel) else 'given'}) does not list "
                             f"its training clips (model.info['clips'])")
        out = [c.subsample(every) for c in clips if str(c.name) not in trained]
        if not out:
            raise ValueError(f"fold model {k} was trained on every given clip: it leaves none out")
        folds.append((model, out))
    return folds




def leave_clips_out_splits(motions: Sequence[Any], folds: int) -> list[tuple[list[Any], list[Any]]]:
    """``(kept, left_out)`` clips of each fold: the clips in name order, clip ``i`` left out by fold
    ``i % K`` (``K = min(folds, clips)``). ``ValueError`` (before any work) when there are fewer than 2
    clips or folds, duplicate names, or a fold leaves out fewer frames than a full-rank covariance needs
    (3 per coordinate: ``3 x 3P`` for ``P`` points with end sites)."""
    clips = sorted(motions, key=lambda m: str(m.name))
    names = [str(m.name) for m in clips]
    if len(set(names)) != len(names):
        raise ValueError(f"leave-clips-out needs distinct clip names, got duplicates in {names}")
    if len(clips) < 2 or folds < 2:
        raise ValueError(f"leave-clips-out needs at least 2 clips and 2 folds, got {len(clips)} clip(s), {folds} fold(s)")
    K = min(int(folds), len(clips))
    P = clips[0].skeleton.num_joints + len(clips[0].skeleton.end_site_names)
    out = []
    for k in range(K):
        left = [m for i, m in enumerate(clips) if i % K == k]
        n = sum(m.num_frames for m in left)
        if n < 3 * P:
            raise ValueError(f"leave-clips-out fold {k + 1}/{K} leaves out {n} frames ({[m.name for m in left]}); a "
                             f"{3 * P} x {3 * P} model error needs at least {3 * P}: use fewer folds or longer clips")
        out.append(([m for i, m in enumerate(clips) if i % K != k], left))
    return out


def train_model_error(motions: Sequence[Any], *, folds: int = 5, num_frames: int | None = 400,
                      max_iter: int = 100, score_every: int = 10, sigma: Any = (0.02, 0.02, 0.04),
                      progress: bool = False, on_fold_start: Any = None, log: Any = None,
                      **train_options: Any) -> ModelErrorCovariance:
    """Leave-clips-out model error made at training time: train ``folds`` cheap fold models and pool their
    errors on the clips each left out (:func:`leave_clips_out_model_error`).

    Fold ``k`` is trained (:func:`estimators.dog.train_dog_model`, ``train_options`` as the model under
    test: tree, latent dims, model options, seed) on the clips whose index in name order ``i`` has
    ``i % folds != k``, on ``num_frames`` frames scaled by the share of frames those clips hold (the frame
    spacing of a ``num_frames``-frame model), ``max_iter`` L-BFGS iterations; it is then fitted to every
    ``score_every``-th frame of the clips it left out (fewer if the left-out clips would give less than 4 frames
    per covariance row).

    Parameters
    ----------
    motions
        The training clips (:class:`skeleton.Motion`, distinct names), at least 2.
    folds
        Number of folds (capped at the number of clips).
    num_frames, max_iter
        Size and iterations of a fold model trained on all clips (the folds' are scaled as above).
    sigma
        Noise scale (m) of the scoring fits (:func:`estimate_model_error`).
    on_fold_start
        ``on_start`` hook of :func:`estimators.dog.train_dog_model` for fold 0 (e.g. a time estimate).
    log
        Called with one line per fold (default: nothing).

    Returns
    -------
    ModelErrorCovariance
        Pooled; ``info`` has the fold recipe, ``seconds`` and per-fold training seconds.
    """
    import time

    from ..dog import train_dog_model

    splits = leave_clips_out_splits(motions, folds)
    K = len(splits)
    total = sum(m.num_frames for m in motions)
    P = motions[0].positions(include_end_sites=True).shape[1]
    t0 = time.perf_counter()
    errs, train_secs = [], []
    for k, (kept, left) in enumerate(splits):
        n = None if num_frames is None else max(2, round(num_frames * sum(m.num_frames for m in kept) / total))
        t1 = time.perf_counter()
        fm = train_dog_model(kept, num_frames=n, max_iter=max_iter, progress=progress,
                             on_start=on_fold_start if k == 0 else None, **train_options)
        train_secs.append(time.perf_counter() - t1)
        n_left = sum(m.num_frames for m in left)
        ev = max(1, min(int(score_every), n_left // (4 * 3 * P)))
        e = estimate_model_error(fm, [m.subsample(ev) for m in left], sigma=sigma, progress=progress)
        errs.append(e)
        if log is not None:
            log(f"model error fold {k + 1}/{K}: trained on {fm.info['num_frames']} frames of {len(kept)} clips "
                f"({train_secs[-1]:.0f} s), scored on {e.info['frames']} frames of {len(left)} left-out clips: "
                f"seen {e.info['mean_error_mm']:.1f} mm, leg hidden {e.info['occluded']['mean_error_mm']:.1f} mm")
    out = ModelErrorCovariance.pool(errs)
    out.info.update({"method": f"leave-clips-out, {K} fold(s), made at training time",
                     "fold_recipe": {"folds": K, "num_frames": num_frames, "max_iter": int(max_iter),
                                     "score_every": int(score_every), "sigma": list(np.broadcast_to(np.asarray(sigma, float), (3,)))},
                     "fold_train_seconds": train_secs, "seconds": time.perf_counter() - t0})
    return out
