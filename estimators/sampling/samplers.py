"""The public sampling functions: :func:`sample_pose_posterior` and :func:`sample_latent_posterior`."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .ensemble import check_run, hdf5_available, refine_and_laplace, run_sampler, thinned
from .options import PosePosteriorOptions, SamplerOptions, split_overrides
from .posteriors import LatentPosterior, PosePosterior
from .results import PosteriorSamples

if TYPE_CHECKING:
    from hgplvm import HGPLVM
    from skeleton import Skeleton

    from ..dog import DogModel
    from ..fitting import FitResult


__all__ = ["sample_pose_posterior", "sample_latent_posterior"]


def _observations(model: DogModel, joints: Any, confidence: Any, skeleton: Any) -> tuple[np.ndarray, np.ndarray]:
    """Joints (T, P, 3) and confidences (T, P) (0 for missing joints), checked against the skeleton."""
    X = np.array(joints, dtype=np.float64)
    if X.ndim == 2:
        X = X[None]
    sk0 = model.skeleton if skeleton is None else skeleton
    J, E = sk0.num_joints, sk0.num_end_sites
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[1] not in (J, J + E):
        raise ValueError(f"joints must be (T, P, 3) with P = {J} (joints) or {J + E} (joints then end sites), "
                         f"got {X.shape}")
    T, P = X.shape[:2]
    C = np.ones((T, P)) if confidence is None else np.array(confidence, dtype=np.float64).reshape(T, P)
    return X, np.where(~np.isfinite(X).all(-1), 0.0, C)


def _likelihood_weights(weights: Any, X: np.ndarray, C: np.ndarray, fit: Any) -> np.ndarray:
    from ..weights import fitting_weights

    T, P = C.shape
    if isinstance(weights, str):
        if weights == "confidence":
            return C
        if weights == "fit":
            return fitting_weights(X, fit.skeleton, C)
        raise ValueError(f"weights must be 'confidence', 'fit' or a (T, P) array, got {weights!r}")
    W = np.asarray(weights, dtype=np.float64)
    if W.shape != (T, P):
        raise ValueError(f"weights must have shape {(T, P)}, got {W.shape}")
    return np.where(~np.isfinite(X).all(-1), 0.0, W)


def _fit_first(model: DogModel, X: np.ndarray, C: np.ndarray, po: PosePosteriorOptions, skeleton: Any,
               fit_options: Mapping[str, Any] | None, progress: bool) -> Any:
    from ..fitting import fit_to_joints

    fo: dict[str, Any] = {"free": po.free, "loss": "squared", "sigma": tuple(np.broadcast_to(np.asarray(po.sigma, float), (3,))),
          "rotation": "yaw" if po.rotation == "fixed" else po.rotation, "estimate_shape": po.shape,
          "up": tuple(float(v) for v in np.asarray(po.up, float).reshape(3))}
    fo.update(fit_options or {})
    return fit_to_joints(model, X, C, skeleton=skeleton, progress=progress, **fo)


def _joint_posterior(res: PosteriorSamples, post: PosePosterior, max_samples: int, seed: int) -> None:
    """Joint positions of a thinned set of post-burn samples, their mean and covariance, into ``res``."""
    rng = np.random.default_rng(seed + 1)
    sub = thinned(res, max_samples, rng)
    Tm, M = sub.shape[:2]
    frames = np.repeat(np.arange(Tm), M)
    with torch.no_grad():
        flat = sub.reshape(-1, post.ndim)
        pts = torch.cat([post.true_points(flat[i:i + 8192], frames[i:i + 8192], rng)
                         for i in range(0, flat.shape[0], 8192)])
    js = pts.numpy().reshape(Tm, M, post.num_points, 3)
    mean = js.mean(1)
    d = js - mean[:, None]
    res.joint_samples, res.joint_mean = js, mean
    res.joint_cov = np.einsum("tmpi,tmpj->tpij", d, d) / max(1, M - 1)
    res.info["joint_samples"] = M


def sample_pose_posterior(
    model: DogModel | str | os.PathLike[str],
    joints: Any,
    confidence: Any = None,
    *,
    fit: FitResult | None = None,
    skeleton: Skeleton | None = None,
    posterior: PosePosteriorOptions | None = None,
    sampler: SamplerOptions | None = None,
    fit_options: Mapping[str, Any] | None = None,
    **overrides: Any,
) -> PosteriorSamples:
    """Posterior samples of the pose of fitted frames (see :mod:`estimators.sampling`).

    Parameters
    ----------
    model
        An :class:`estimators.dog.DogModel` with an H-GPLVM prior, or a path to one.
    joints : (T, P, 3) or (P, 3)
        Camera-space observed joints (m), ``P`` = joints or joints then end sites; NaN = missing.
    confidence : (T, P), optional
        Per-joint confidence (0 removes a joint); missing joints get 0.
    fit
        A :class:`estimators.fitting.FitResult` of these joints to start from; None fits them first with
        :func:`estimators.fitting.fit_to_joints` (``loss="squared"``, the posterior's ``sigma``, ``free``,
        ``rotation``, ``up``, ``estimate_shape=shape``, plus ``fit_options``).
    skeleton
        The skeleton (default the fit's).
    posterior
        :class:`PosePosteriorOptions`: ``sigma``, ``noise``/``df``, ``weights``, ``free``, ``rotation``,
        ``tree_variance``, ``model_error``, ``shape``, ``up``. ``model_error="none"`` takes the decoded
        pose as the pose; otherwise a covariance of the prior's error in the points is added to the noise
        of the visible joints and gives the true joints a conditional Gaussian around the decoded pose
        (:meth:`PosePosterior.linearise`): ``"gp"`` the leaves' predictive variance, linearised at the
        mode; a :class:`ModelErrorCovariance` an empirical covariance measured leave-clips-out
        (:func:`leave_clips_out_model_error`, the default way; the bench and ``hgplvm sample
        --model-error-folds`` use it).
    sampler
        :class:`SamplerOptions`: ``walkers``, ``steps``, ``burn``, ``thin_by``, ``moves``, ``refine_iter``,
        ``init_scale``, ``max_samples`` (joint positions per frame), ``backend``, ``seed``, ``progress``.
    fit_options
        Extra :class:`~estimators.fitting.FitOptions` fields of the first fit.
    **overrides
        Single fields of either options record, e.g. ``steps=500``, ``free="root"``, ``sigma=0.03``
        (``max_joint_samples`` is accepted for ``max_samples``).

    Returns
    -------
    PosteriorSamples
        ``kind="pose"``, with the joints' posterior.
    """
    from ..dog import DogModel

    po, so = split_overrides(posterior, sampler, overrides)
    t_start = time.perf_counter()
    if so.backend is not None:
        hdf5_available()
    if not isinstance(model, DogModel):
        model = DogModel.load(model)
    X, C = _observations(model, joints, confidence, skeleton)
    T = X.shape[0]
    check_run(so.walkers or 2, so.steps, so.thin_by)
    if fit is None:
        fit = _fit_first(model, X, C, po, skeleton, fit_options, so.progress)
    if fit.joints.shape[0] != T:
        raise ValueError(f"the fit has {fit.joints.shape[0]} frames, the joints {T}")
    W = _likelihood_weights(po.weights, X, C, fit)
    # the fit's skeleton (the shape model's, when the fit estimated it) unless one is given or sampled
    sk = skeleton if skeleton is not None else (model.skeleton if po.shape else fit.skeleton)
    shape_model = None
    if po.shape:
        if fit.shape_coefficients is None:
            raise ValueError("shape=True needs a fit with shape coefficients (fit_to_joints(estimate_shape=True))")
        from skeleton.shape import ShapeModel

        shape_model = getattr(model, "shape_model", None) or ShapeModel.default_dog(sk)
    post = PosePosterior(model, X, W, fit.latents, fit.rotation, fit.translation, skeleton=sk,
                         shape_model=shape_model, shape_coefficients=fit.shape_coefficients, options=po)
    max_std = np.concatenate([np.full(post.nlat, 1.0), np.full(post.nrot, 0.5), np.full(post.ntr, 0.5),
                              np.full(post.nshape, 1.0)])
    x0 = post.start()
    if post.model_error != "none":  # linearise at the mode without it
        x0, _ = refine_and_laplace(post, x0, so.refine_iter, max_std, laplace=False)
        post.linearise(x0)
    me = po.model_error
    info = {"sigma": post.sigma.tolist(), "noise": po.noise, "df": po.df if po.noise == "student_t" else None,
            "free": po.free, "rotation": po.rotation,
            "tree_variance": po.tree_variance if po.free == "all" else None, "shape": po.shape,
            "weights": po.weights if isinstance(po.weights, str) else "array",
            "model_error": me if isinstance(me, str) else "empirical",
            "fit_objective": np.asarray(fit.objective).tolist(), "fit_seconds": float(fit.seconds)}
    walkers = so.walkers if so.walkers is not None else max(32, 2 * post.ndim + 2)
    res = run_sampler(post, x0, walkers, so, "pose", info, max_std)
    _joint_posterior(res, post, so.max_samples, so.seed)
    res.info["seconds"] = time.perf_counter() - t_start
    res.info["flagged_frames"] = np.flatnonzero(np.asarray(fit.flagged)).tolist()
    return res


def sample_latent_posterior(
    model: HGPLVM | DogModel,
    Y: Any,
    mask: Any = None,
    *,
    free: str = "all",
    root: str | None = None,
    start: Mapping[str, Any] | None = None,
    sampler: SamplerOptions | None = None,
    **overrides: Any,
) -> PosteriorSamples:
    """Posterior samples of the latents of new feature rows ``Y`` (T, D) (see :mod:`estimators.sampling`).

    Parameters
    ----------
    model
        An :class:`hgplvm.HGPLVM` (or a :class:`estimators.dog.DogModel`).
    Y, mask
        New rows (Y's units) and the observed columns (True; default every finite entry).
    free : {"all", "root"}
    root
        Root to sample under (several roots: required).
    start
        Latents ``{node: (T, q)}`` to start from; None projects with :meth:`hgplvm.HGPLVM.project`.
    sampler, **overrides
        :class:`SamplerOptions` and single fields of it, as :func:`sample_pose_posterior`
        (``max_samples``: decoded features per row; ``max_feature_samples`` is accepted for it).

    Returns
    -------
    PosteriorSamples
        ``kind="latent"`` with ``feature_mean`` and ``feature_var``.
    """
    _, so = split_overrides(None, sampler, overrides, posterior_fields=False)
    t_start = time.perf_counter()
    if so.backend is not None:
        hdf5_available()
    post = LatentPosterior(model, Y, mask, free=free, root=root)
    prior = post.prior
    if start is None:
        Yv = torch.where(post.mask, post.Yn * prior.Y_scale + prior.Y_mean, torch.zeros_like(post.Yn))
        proj = prior.project(Yv, post.mask, root=post.root, free=free)
        start = proj.latents
    T = post.num_frames
    x0 = np.concatenate([np.asarray(start[n], dtype=np.float64).reshape(T, -1) for n in post.dims], 1)
    n = post.ndim
    walkers = so.walkers if so.walkers is not None else max(32, 2 * n + 2)
    info = {"free": free, "root": post.root, "observed_columns": post.mask.sum(1).tolist()}
    res = run_sampler(post, x0, walkers, so, "latent", info, np.full(n, 1.0))
    rng = np.random.default_rng(so.seed + 1)
    sub = thinned(res, so.max_samples, rng)
    Tm, M = sub.shape[:2]
    mean_t, var_t = post.features(sub.reshape(-1, n))
    mean = mean_t.numpy().reshape(Tm, M, -1)
    var = var_t.numpy().reshape(Tm, M, -1)
    res.feature_mean = mean.mean(1)
    res.feature_var = mean.var(1) + var.mean(1)
    res.info["seconds"] = time.perf_counter() - t_start
    res.info["feature_samples"] = M
    return res
