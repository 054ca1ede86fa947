"""Weighted fitting of a motion prior to 3D joints: :func:`fit_to_joints`.

Model
-----
For every frame, the fitted joints are ``R @ FK(skeleton, pose(features(z))) + t``: latent variables ``z``
of the prior decode to a feature row (:mod:`estimators.decoding`), the feature layout turns it into local
rotations and the root height (:meth:`skeleton.features.FeatureLayout.from_features`), forward kinematics
gives the joints in the model's heading frame, and a rigid transform ``(R, t)`` (model frame -> camera)
places them in camera space. ``R`` is a rotation about the camera's up axis (``rotation="yaw"``; the
camera is level) or any rotation (``rotation="full"``).

Objective (per frame, minimised)::

    sum_j W_j rho(|(x_j - y_j) / sigma|)  +  prior_weight * (-log p(z))  [+ shape prior]

with ``W = W1 * W2 * confidence`` (:mod:`estimators.weights`), ``sigma`` the input noise (metres, scalar or
per camera axis), ``rho`` squared (``0.5 r^2``), Huber or Geman-McClure (``loss``, threshold
``loss_scale`` in units of sigma), and ``-log p(z)`` the prior's: the root's ``N(0, I)``, plus with
``free="all"`` every internal node's predictive density of its children's latents.

Stages, batched over all frames at once (a frame's problem is independent of the others):

1. **starts**: every training pose (decoded at its training latents) is aligned to every frame in closed
   form (weighted yaw + translation; ``rotation="full"``: a rotation-invariant pre-screen on pairwise
   distances, then weighted Kabsch), the best candidates are re-aligned with robust (IRLS) weights and
   the ``starts`` best kept, each with the training latents of every node;
2. **optimisation** from every start: every node's latent and the rigid transform with the tree as the
   prior (``free="all"``; optionally after ``coarse_iter`` root-only iterations), or the root latent
   (``free="root"``; flat GPLVM and PCA: their latent), or the transform alone (``free="none"``);
3. **combination**: the ``hypotheses`` best optimised starts of a frame are combined into one pose, by
   default their mean (chordal means of the local rotations): an approximation of the posterior mean
   over the posterior's modes. It matters most for joints the frame does not see (occluded legs; the
   single-hypothesis figures are in bench/RESULTS.md, "estimators: fitting on the evaluation protocol").

The optimiser is a per-frame L-BFGS run on the whole batch (:func:`hgplvm.optim.batched_lbfgs`): one batched objective
and gradient evaluation per iteration, an Armijo backtracking line search per frame, frames that have
converged leave the batch.

Sequences (``sequence=True``): each frame also starts from its neighbours' best starts, and
``smoothness > 0`` adds ``smoothness * sum_t |x_t - x_{t-1}|^2 / sigma^2`` over the joints, optimised
jointly over the whole sequence after the per-frame stages. ``init=`` a previous :class:`FitResult`
warm-starts every frame from its last frame (streaming).

Frames with fewer than ``min_visible`` points of positive weight are *flagged*: they are not fitted and
get the pose and transform of the nearest fitted frame (``FitResult.flagged``).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass, field, fields, replace
from itertools import pairwise
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from skeleton import Motion, Skeleton, forward_kinematics

from ._files import savez_atomic
from .alignment import sum3
from .decoding import Decoder, PoolDecoder, make_decoder
from .fit_adaptive import adaptive_stage
from .fit_checks import DTYPES as _DTYPES
from .fit_checks import check_joints as _check_input
from .fit_checks import check_skeleton as _check_skeleton
from .fit_checks import resolve_options as _resolve_options
from .fit_input import check_per_frame_only, completed_input, point_refined
from .fit_options import FitOptions
from .fit_problem import Fitter, StageProblem
from .fit_state import CombinedPose, FrameFits, Hypotheses, Stage
from .robust import LOSSES, rho
from .weights import fitting_weights

if TYPE_CHECKING:
    from skeleton.shape import ShapeModel

    from .dog import DogModel

__all__ = ["fit_to_joints", "FitResult", "LOSSES"]  # FitOptions (estimators.fit_options) is importable from here too


# ---------------------------------------------------------------------------------------------- result
@dataclass(eq=False)
class FitResult:
    """What :func:`fit_to_joints` returns (numpy arrays, metres, camera space).

    Attributes
    ----------
    joints : (T, P, 3)
        Fitted joints (``P`` as the input: joints, or joints then end sites). With ``hypotheses > 1`` the
        pose is the weighted mean of the frame's fitted hypotheses (an approximate posterior mean: chordal
        means of the local rotations, mean root position), a valid pose of the skeleton.
    map_joints : (T, P, 3)
        The joints of the best hypothesis alone (the one whose ``latents``, ``features``, ``rotation`` and
        ``translation`` are reported); equal to ``joints`` when ``hypotheses == 1``.
    local_rotations : (T, J, 3, 3)
        Local joint rotations of ``joints``; the root's is its rotation in camera space.
    root_translation : (T, 3)
        The root's position in camera space.
    rotation, translation : (T, 3, 3), (T, 3)
        The rigid transform model frame -> camera of each frame.
    features : (T, D)
        The decoded feature rows.
    latents : dict str -> (T, q)
        The prior's latents (every node for an H-GPLVM; ``"pca"`` for PCA; empty for nearest neighbour).
    objective : (T,)
        The minimised objective per frame (NaN for flagged frames).
    flagged : (T,) bool
        Frames with too few visible joints (not fitted; pose of the nearest fitted frame).
    weights : (T, P)
        ``W = W1 * W2 * confidence`` used.
    start_index : (T,)
        The training frame of each frame's best start.
    skeleton : Skeleton
        The skeleton of the fit (given, or estimated with the shape model).
    shape_coefficients : (K,) or None
    seconds : float
        Wall-clock time of the fit.
    frames_per_second : float
        Throughput of the fit (fitted frames per wall-clock second; ``fps`` is a deprecated alias: it is
        not the motion's frame rate, which :meth:`to_motion` takes).
    timings : dict str -> float
        Seconds per stage (and objective evaluations per frame, ``<stage>_row_evals``).
    """

    joints: np.ndarray
    map_joints: np.ndarray
    local_rotations: np.ndarray
    root_translation: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    features: np.ndarray
    latents: dict[str, np.ndarray]
    objective: np.ndarray
    flagged: np.ndarray
    weights: np.ndarray
    start_index: np.ndarray
    skeleton: Skeleton
    shape_coefficients: np.ndarray | None = None
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    @property
    def frames_per_second(self) -> float:
        """Fitted frames per wall-clock second (throughput)."""
        return self.num_frames / self.seconds if self.seconds > 0 else math.inf

    @property
    def fps(self) -> float:
        """Deprecated alias of :attr:`frames_per_second` (a throughput, not a frame rate)."""
        warnings.warn("FitResult.fps is deprecated: use frames_per_second (throughput)", DeprecationWarning,
                      stacklevel=2)
        return self.frames_per_second

    def to_motion(self, fps: float = 30.0, name: str = "fit") -> Motion:
        """The fitted motion (camera space) as a :class:`skeleton.Motion`."""
        return Motion(self.skeleton, self.local_rotations, self.root_translation, None, fps=fps, name=name)

    def write_bvh(self, path: str | os.PathLike[str], fps: float = 30.0, unit: str = "cm") -> None:
        """Write the fitted motion as BVH (camera space; open it in Blender or any BVH viewer)."""
        from skeleton import write_bvh

        write_bvh(path, self.to_motion(fps), unit=unit)

    def save_npz(self, path: str | os.PathLike[str]) -> None:
        """Write every array to an ``.npz`` (atomically)."""
        arrays = {
            "joints": self.joints, "map_joints": self.map_joints, "local_rotations": self.local_rotations,
            "root_translation": self.root_translation, "rotation": self.rotation,
            "translation": self.translation, "features": self.features, "objective": self.objective,
            "flagged": self.flagged, "weights": self.weights, "start_index": self.start_index,
            "offsets": self.skeleton.offsets, "joint_names": np.array(self.skeleton.names),
        }
        for k, v in self.latents.items():
            arrays[f"latent_{k}"] = v
        if self.shape_coefficients is not None:
            arrays["shape_coefficients"] = self.shape_coefficients
        savez_atomic(path, arrays)


# ---------------------------------------------------------------------------------------------- checks
def _encoder_option(model: Any, init: Any, refine: int | None) -> tuple[Any, FitResult | None, int | None]:
    """(dog encoder or None, the streaming init or None, refine iterations) of fit_to_joints' arguments."""
    if isinstance(init, str):
        if init not in ("encoder", "window_encoder", "starts"):
            raise ValueError(f"init must be a FitResult, 'encoder', 'window_encoder' or 'starts', got {init!r}")
        if init in ("encoder", "window_encoder"):
            from .dog_encoder import DEFAULT_REFINE, dog_encoder
            from .window_encoder import window_encoder

            enc = dog_encoder(model) if init == "encoder" else window_encoder(model)
            if enc is None and init == "encoder":
                raise ValueError("init='encoder' needs a model file with a dog encoder: add one with "
                                 "`hgplvm train-encoder MODEL` (`hgplvm train` on BVH clips trains one unless --no-encoder)")
            if enc is None:
                raise ValueError("init='window_encoder' needs a model file with a window encoder: add one with "
                                 "`hgplvm train-encoder MODEL --window --clips CLIPS`")
            if refine is None:  # the encoder alone; the refined path for an encoder trained for it
                from .dog_encoder import REFINE_ITERATIONS, DogEncoder

                refine = REFINE_ITERATIONS if isinstance(enc, DogEncoder) and enc.legacy else DEFAULT_REFINE
            refine = int(refine)
            if refine < 0:
                raise ValueError(f"refine must be >= 0, got {refine}")
            return enc, None, refine
        init = None
    if refine is not None:
        raise ValueError(f"refine (got {refine}) needs init='encoder'")
    return None, init, None


# ---------------------------------------------------------------------------------------------- stages
def _stages(model: DogModel, opt: FitOptions, last_only: bool = False) -> list[Stage]:
    """The optimisation stages.

    ``free="all"`` with a tree: an optional root-only stage of ``coarse_iter`` iterations, then the
    all-latent stage of ``fine_iter``. Otherwise (root latent, flat GPLVM, PCA coefficients, or the rigid
    transform alone) one stage of ``coarse_iter + fine_iter`` iterations. ``last_only``: only the last
    stage is built (the encoder path's; its root decoder is then never made; a flat GPLVM then gets the
    all-latent stage too, for its encoder's feature residual).
    """
    dt = _DTYPES[opt.gp_dtype]
    if opt.free == "none":
        return [Stage("rigid", make_decoder(model.prior, "none"), opt.coarse_iter + opt.fine_iter)]
    # a flat GPLVM (one node) takes the all-latent stage on the encoder's path only (its feature residual)
    fine = (opt.free == "all" and (model.kind == "hgplvm" or (last_only and model.kind == "flat"))
            and (opt.fine_iter > 0 or last_only))  # the encoder path refines `refine` iterations, not fine_iter
    if not fine:
        root = make_decoder(model.prior, "root", prior_variance=opt.prior_variance, dtype=dt)
        return [Stage("coarse", root, opt.coarse_iter + opt.fine_iter)]
    stages: list[Stage] = []
    if opt.coarse_iter > 0 and not last_only:
        root = make_decoder(model.prior, "root", prior_variance=opt.prior_variance, dtype=dt)
        stages.append(Stage("coarse", root, opt.coarse_iter))
    stages.append(Stage("fine", make_decoder(model.prior, "all", prior_variance=opt.prior_variance, dtype=dt,
                                             variance_floor=opt.variance_floor, residual=opt.residual,
                                             missing=opt.missing, conditional=_conditional(opt)),
                        opt.fine_iter))
    return stages


def _check_unread_sequence_options(opt: FitOptions) -> None:
    """Before a per-frame fit (with or without the smoothing): ``sequence_options`` that only the whole-clip fit
    reads are an error (they were ignored)."""
    unread = _unread_sequence_options(opt.sequence_options) if opt.sequence_options is not None else []
    if unread:
        why = ("which this model (no learnt dynamics) runs only with dynamics_weight=0 in sequence_options; without "
               "it sequence=True fits per frame and smooths (FitOptions.smoothness)" if opt.sequence and opt.dynamics
               else "they need sequence=True (and dynamics=True); the per-frame fit reads none of them")
        raise ValueError(f"sequence_options {unread} belong to the whole-clip fit: {why}")


def _unread_sequence_options(options: Any) -> list[str]:
    """The fields of ``options`` (checked as :class:`~estimators.sequence.SequenceOptions`: unknown keys and bad
    values are errors) that only the whole-clip fit reads, given other than their defaults: all but ``fps``
    and ``completion`` 0 (off), which the per-frame paths accept from any caller."""
    from .sequence import SequenceOptions

    so, default = SequenceOptions.from_mapping(options), SequenceOptions()
    return [f.name for f in fields(SequenceOptions) if f.name != "fps" and getattr(so, f.name) != getattr(default, f.name)
            and not (f.name == "completion" and so.completion == 0)]


def _conditional(opt: FitOptions) -> dict[str, Any]:
    """The :class:`hgplvm.conditional.LeafConditional` keywords of ``opt``."""
    return {"bandwidth": float(opt.conditional_bandwidth),
            "hidden_bandwidth": float(opt.conditional_hidden_bandwidth) or None,
            "neighbours": int(opt.conditional_neighbours) or None, "weights": opt.conditional_weights,
            "adaptive": bool(opt.conditional_adaptive) and opt.conditional_neighbours > 0}


def _starts(fitter: Fitter, stage: Stage, frames: torch.Tensor, init: FitResult | None,
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Start pool indices (B, S), rotations (B, S, 3, 3) and translations (B, S, 3) of ``frames``; with
    ``sequence`` also the neighbours' best starts, with ``init`` its last frame's start."""
    B = frames.numel()
    extra = None
    if init is not None:
        extra = torch.as_tensor(np.full((B, 1), int(init.start_index[-1])), dtype=torch.int64)
    pick, R, t = fitter.select_starts(stage.decoder, frames, extra)
    if fitter.opt.sequence and B > 1:
        def neighbours(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return torch.cat([x[:1, :1], x[:-1, :1]]), torch.cat([x[1:, :1], x[-1:, :1]])

        pick = torch.cat([pick, *neighbours(pick)], 1)
        R = torch.cat([R, *neighbours(R)], 1)
        t = torch.cat([t, *neighbours(t)], 1)
    return pick, R, t


def _add_timing(timings: dict[str, float], name: str, seconds: float, row_evals: float) -> None:
    timings[name] = timings.get(name, 0.0) + seconds
    timings[f"{name}_row_evals"] = timings.get(f"{name}_row_evals", 0.0) + row_evals


def _first_stage(fitter: Fitter, stage: Stage, frames: torch.Tensor, pick: torch.Tensor, R: torch.Tensor,
                 t: torch.Tensor, H: int, progress: bool) -> tuple[Hypotheses, torch.Tensor, int]:
    """The first stage from every start: ``prune_iter`` iterations, the ``H`` best starts per frame kept,
    then the rest of the stage's iterations. Returns the (B * H) hypotheses, their pool indices and the
    objective evaluations."""
    opt, dec = fitter.opt, stage.decoder
    B, S = pick.shape
    flat_pick = pick.reshape(-1)
    z = {k: v.to(fitter.dtype) for k, v in dec.pool_latents(flat_pick).items()}
    if isinstance(dec, PoolDecoder):
        dec.set_rows(flat_pick)
    it1 = min(opt.prune_iter, stage.iterations) if S > H else stage.iterations
    start = Hypotheses(z, R.reshape(-1, 3, 3), t.reshape(-1, 3), torch.zeros(B * S, dtype=fitter.dtype))
    run = fitter.run_stage(dec, start, frames.repeat_interleave(S), it1, stage.name, progress, flat_pick)
    evals = run.evaluations
    fs = run.hypotheses.finite_objective().reshape(B, S)
    keep = torch.topk(fs, H, dim=1, largest=False).indices  # (B, H)
    sel = (torch.arange(B)[:, None] * S + keep).reshape(-1)
    state = replace(run.hypotheses.take(sel), objective=fs.reshape(-1)[sel])
    pool = flat_pick[sel]
    if isinstance(dec, PoolDecoder):
        dec.set_rows(pool)
    rest = stage.iterations - it1
    cols = dec.leaf_columns()
    if rest > 0 and cols is not None:  # hidden leaves to the start the prior gives them after the pruning
        hid = fitter.hidden_leaves(cols, frames.repeat_interleave(H))
        state = replace(state, latents=dec.reseat_hidden(state.latents, hid))
    if rest > 0:
        more = fitter.run_stage(dec, state, frames.repeat_interleave(H), rest, stage.name, progress)
        evals += more.evaluations
        new = more.hypotheses
        state = new.where(torch.isfinite(new.objective) & (new.objective <= state.objective), state)
    return state, pool, evals


def _fit_frames(fitter: Fitter, stages: list[Stage], frames: torch.Tensor, init: FitResult | None,
                progress: bool, timings: dict[str, float]) -> FrameFits:
    """Starts, then the stages; the first stage runs ``prune_iter`` iterations from every start before the
    ``hypotheses`` best starts per frame are kept. Returns each frame's best hypothesis (and, with several
    hypotheses, their combination)."""
    opt = fitter.opt
    B = frames.numel()
    t0 = time.perf_counter()
    pick, R, t = _starts(fitter, stages[0], frames, init)
    timings["starts"] = timings.get("starts", 0.0) + time.perf_counter() - t0
    H = 1 if opt.free == "none" else max(1, min(opt.hypotheses, pick.shape[1]))  # nearest neighbour: one pose
    t1 = time.perf_counter()
    state, pool, evals = _first_stage(fitter, stages[0], frames, pick, R, t, H, progress)
    _add_timing(timings, stages[0].name, time.perf_counter() - t1, evals / max(1, B))
    rows = frames.repeat_interleave(H)
    for prev, stage in pairwise(stages):
        t1 = time.perf_counter()
        start = replace(state, latents=stage.decoder.start_from(prev.decoder.all_latents(state.latents)))
        run = fitter.run_stage(stage.decoder, start, rows, stage.iterations, stage.name, progress)
        # the objectives of two stages differ (priors): keep the new stage wherever it is finite
        state = run.hypotheses.where(torch.isfinite(run.hypotheses.objective), start)
        _add_timing(timings, stage.name, time.perf_counter() - t1, run.evaluations / max(1, B))
    final = stages[-1].decoder
    if opt.adaptive_sigma > 0 and (opt.adaptive_iter > 0 or opt.adaptive_axes) and opt.free != "none":
        t1 = time.perf_counter()
        state, evals = adaptive_stage(fitter, final, state, rows, H, progress)
        if evals:
            _add_timing(timings, "adaptive", time.perf_counter() - t1, evals / max(1, B))
    cols = final.leaf_columns()
    if cols is not None:  # hidden leaves as the prior sets them after the fit (no data term depends on them)
        state = replace(state, latents=final.fill_hidden(state.latents, fitter.hidden_leaves(cols, rows)))
    fs = state.finite_objective().reshape(B, H)
    best = fs.argmin(1)
    sel = torch.arange(B) * H + best
    combined = _combine(fitter, final, state, pool, frames) if H > 1 else None
    chosen = replace(state.take(sel), objective=fs.gather(1, best[:, None])[:, 0])
    return FrameFits(chosen, pool[sel], final, combined)


def _combine(fitter: Fitter, dec: Decoder, state: Hypotheses, pool: torch.Tensor, frames: torch.Tensor,
             ) -> CombinedPose:
    """The posterior-mean pose of each frame's ``H`` fitted hypotheses (``state``: B * H rows, frame-major):
    weighted chordal means of every local rotation (the root's in camera space) and the mean root position.

    Weights per hypothesis: ``"mean"`` uniform; ``"softmin"`` ``exp(-(f - f_min) / temperature)``;
    ``"parts"`` softmin for the joints of parts with a visible point and uniform for the joints of parts
    the frame does not see at all (their posterior is broad: the mean of the hypotheses is the better
    estimate, while the visible parts are pinned by the data)."""
    opt = fitter.opt
    B = frames.numel()
    H = len(state) // B
    with torch.no_grad():
        if isinstance(dec, PoolDecoder):
            dec.set_rows(pool)
        Rl, root = fitter.body.pose(dec.features(state.latents))
        R = state.rotation
        Rl = torch.cat([(R @ Rl[:, 0])[:, None], Rl[:, 1:]], dim=1)
        rc = (R @ root[..., None])[..., 0] + state.translation
        f = state.finite_objective().reshape(B, H)
        J = Rl.shape[1]
        uniform = torch.isfinite(f).to(f.dtype)
        uniform = uniform / uniform.sum(1, keepdim=True)
        soft = torch.exp(-(f - f.min(1, keepdim=True).values) / opt.temperature)
        soft = soft / soft.sum(1, keepdim=True)
        if opt.combine == "mean":
            wj = uniform[:, :, None].expand(B, H, J)
        elif opt.combine == "softmin":
            wj = soft[:, :, None].expand(B, H, J)
        else:
            unseen = fitter.unseen_joints(frames)  # (B, J)
            wj = torch.where(unseen[:, None, :], uniform[:, :, None], soft[:, :, None])
        w = wj[:, :, 0]
        M = (wj[..., None, None] * Rl.reshape(B, H, J, 3, 3)).sum(1)
        U, _, Vh = torch.linalg.svd(M)
        d = torch.sign(torch.linalg.det(U @ Vh))
        Vh = torch.cat([Vh[..., :2, :], Vh[..., 2:, :] * d[..., None, None]], dim=-2)
        pm = (w[..., None] * rc.reshape(B, H, 3)).sum(1)
    return CombinedPose(U @ Vh, pm)


def _smooth(fitter: Fitter, fits: FrameFits, frames: torch.Tensor) -> FrameFits:
    """Joint refinement of the whole sequence with a velocity penalty on the joints; the result is the
    best hypotheses' smoothed sequence (no combination)."""
    opt = fitter.opt
    dec = fits.decoder
    dec.set_reference(fits.best.latents)
    prob = StageProblem(fitter, dec, frames, fits.best.rotation)
    x = prob.pack(fits.best.latents, fits.best.translation).requires_grad_(True)
    rows = torch.arange(x.shape[0])
    lam = opt.smoothness
    optim = torch.optim.LBFGS([x], lr=1.0, max_iter=opt.smooth_iter, max_eval=opt.smooth_iter * 2,
                              history_size=20, line_search_fn="strong_wolfe",
                              tolerance_grad=1e-9, tolerance_change=1e-12)
    consecutive = (frames[1:] - frames[:-1]) == 1

    def closure() -> torch.Tensor:
        optim.zero_grad()
        zz, RR, tt = prob.unpack(x, rows)
        f = prob(x, rows)
        pts = fitter.body.points(dec.features(zz)) @ RR.transpose(-1, -2) + tt[:, None]
        v = ((pts[1:] - pts[:-1]) / fitter.sigma) ** 2
        smooth = 0.5 * lam * (v.sum((-1, -2)) * consecutive).sum()
        loss = f.sum() + smooth
        loss.backward()
        return loss

    optim.step(closure)
    with torch.no_grad():
        zz, RR, tt = prob.unpack(x.detach(), rows)
        f = prob(x.detach(), rows)
    best = Hypotheses({k: v.detach() for k, v in zz.items()}, RR, tt, f)
    return replace(fits, best=best, combined=None, features=None, points=None, pose=None)  # decoded anew


# ---------------------------------------------------------------------------------------------- shape
def _initial_shape(shape_model: ShapeModel, X: np.ndarray, W: np.ndarray, sk: Skeleton) -> np.ndarray:
    """Shape coefficients from the median bone lengths of the input (bones with both ends visible)."""
    P = X.shape[1]
    parents = np.concatenate([[-1], sk.parents[1:], sk.end_site_parents])[:P]
    L = np.full(P, np.nan)
    for j in range(1, P):
        p = parents[j]
        vis = (W[:, j] > 0) & (W[:, p] > 0)
        if vis.sum() >= 3:
            L[j] = np.median(np.linalg.norm(X[vis, j] - X[vis, p], axis=-1))
    ref = np.concatenate([sk.bone_lengths(), sk.end_site_lengths()])[:P]
    mask = np.isfinite(L) & (ref > 0) & (L > 0)
    if mask.sum() < shape_model.num_components:
        return np.zeros(shape_model.num_components)
    Lf = np.where(mask, L, ref)
    c = shape_model.coefficients(Lf, mask=mask)
    return np.clip(np.asarray(c, dtype=np.float64), -3.0, 3.0)


def _refine_shape(fitter: Fitter, shape_model: ShapeModel, fits: FrameFits, frames: torch.Tensor,
                  coeffs: np.ndarray, sk_base: Skeleton) -> np.ndarray:
    """Shape coefficients shared by all frames, poses and transforms held fixed (L-BFGS)."""
    best = fits.best
    with torch.no_grad():
        Rl, root = fitter.body.pose(fits.decoder.features(best.latents))
    c = torch.as_tensor(coeffs, dtype=fitter.dtype).clone().requires_grad_(True)
    opt = fitter.opt
    sites = fitter.body.sites
    optim = torch.optim.LBFGS([c], lr=1.0, max_iter=30, max_eval=60, line_search_fn="strong_wolfe")
    y, w = fitter.y[frames], fitter.w[frames]
    J = sk_base.num_joints

    def closure() -> torch.Tensor:
        optim.zero_grad()
        off = shape_model.offsets(c, sk_base, include_end_sites=sites)
        pts = forward_kinematics(sk_base, Rl, root, offsets=off[:J], include_end_sites=sites,
                                 end_site_offsets=off[J:] if sites else None)
        cam = pts @ best.rotation.transpose(-1, -2) + best.translation[:, None]
        s = sum3(((cam - y) / fitter.sigma) ** 2)
        loss = (w * rho(s, opt.loss, opt.loss_scale)).sum() - shape_model.log_prior(c)
        loss.backward()
        return loss

    optim.step(closure)
    return c.detach().cpu().numpy().astype(np.float64)


# ---------------------------------------------------------------------------------------------- result
def _nearest_fitted(frames: np.ndarray, T: int) -> np.ndarray:
    """``(T,)`` for every frame the position in ``frames`` (sorted fitted frames) of the nearest one."""
    src = np.searchsorted(frames, np.arange(T)).clip(0, len(frames) - 1)
    left = (src - 1).clip(0)
    closer_left = np.abs(frames[left] - np.arange(T)) < np.abs(frames[src] - np.arange(T))
    return np.where(closer_left, left, src)


def _result(fitter: Fitter, fits: FrameFits, X: np.ndarray, W: np.ndarray, flagged: np.ndarray,
            frames: torch.Tensor, sk: Skeleton, coeffs: np.ndarray | None, seconds: float,
            timings: dict[str, float]) -> FitResult:
    """The :class:`FitResult`: fitted frames from ``fits``, flagged ones from the nearest fitted frame."""
    dec, best = fits.decoder, fits.best
    R, t = best.rotation, best.translation
    with torch.no_grad():
        if isinstance(dec, PoolDecoder):
            dec.set_rows(fits.start_index)
        Y = dec.features(best.latents) if fits.features is None else fits.features
        if fits.features is not None and fits.points is not None and fits.pose is not None:
            (Rl, root), pts = fits.pose, fits.points
        else:
            Rl, root = fitter.body.pose(Y)
            pts = fitter.body.points_of_pose(Rl, root)
        map_cam = pts @ R.transpose(-1, -2) + t[:, None]
        Rl = torch.cat([(R @ Rl[:, 0])[:, None], Rl[:, 1:]], dim=1)
        root_cam = (R @ root[..., None])[..., 0] + t
        cam = map_cam
        if fits.combined is not None:
            Rl, root_cam = fits.combined.local_rotations, fits.combined.root
            cam = fitter.body.points_of_pose(Rl, root_cam)
        lat = dec.all_latents(best.latents)
        if fitter.opt.temporal_filter > 0 and frames.numel() > 1:  # estimators.temporal_filter
            from .temporal_filter import filter_over_time as filt
            from .temporal_filter import project_rotations

            T, s = X.shape[0], float(fitter.opt.temporal_filter)
            Y, t, lat = filt(Y, frames, T, s), filt(t, frames, T, s), {k: filt(v, frames, T, s) for k, v in lat.items()}
            R = project_rotations(filt(R, frames, T, s))
            Rm, root = fitter.body.pose(Y)
            map_cam = cam = fitter.body.points_of_pose(Rm, root) @ R.transpose(-1, -2) + t[:, None]
            Rl = torch.cat([(R @ Rm[:, 0])[:, None], Rm[:, 1:]], dim=1)
            root_cam = (R @ root[..., None])[..., 0] + t
            if fits.combined is not None:
                Rl, root_cam = project_rotations(filt(Rl, frames, T, s)), filt(root_cam, frames, T, s)
                cam = fitter.body.points_of_pose(Rl, root_cam)
    src = _nearest_fitted(frames.numpy(), X.shape[0])

    def take(a: torch.Tensor) -> np.ndarray:
        return a.detach().cpu().numpy().astype(np.float64)[src]

    obj = take(best.objective)
    obj[flagged] = np.nan
    out = FitResult(
        joints=take(cam), map_joints=take(map_cam), local_rotations=take(Rl), root_translation=take(root_cam),
        rotation=take(R), translation=take(t), features=take(Y), latents={k: take(v) for k, v in lat.items()},
        objective=obj, flagged=flagged.copy(), weights=W, start_index=fits.start_index.numpy()[src], skeleton=sk,
        shape_coefficients=None if coeffs is None else np.asarray(coeffs, dtype=np.float64),
        seconds=seconds, timings=timings,
    )
    if not np.isfinite(out.joints).all():
        raise RuntimeError("internal error: the fit produced non-finite joints")
    return out


# ---------------------------------------------------------------------------------------------- driver
def fit_to_joints(
    model: DogModel | str | os.PathLike[str],
    joints: Any,
    confidence: Any = None,
    *,
    skeleton: Skeleton | None = None,
    init: FitResult | str | None = None,
    refine: int | None = None,
    options: FitOptions | None = None,
    progress: bool = False,
    **overrides: Any,
) -> FitResult:
    """Fit a trained motion prior to 3D joints (see the module docstring).

    Parameters
    ----------
    model
        A :class:`estimators.dog.DogModel` (a trained H-GPLVM, flat GPLVM, PCA prior or pose library with
        its feature layout), or a path to one.
    joints
        ``(T, P, 3)`` metres in camera space; ``P`` = the skeleton's joints, or joints then end sites.
        NaN (all three coordinates) marks a missing joint.
    confidence
        ``(T, P)`` non-negative per-joint confidences (default 1); 0 removes a joint.
    skeleton
        The dog's skeleton (the model's topology); default the model's. With ``estimate_shape=True`` it is
        the shape model's starting point.
    init
        A previous result: every frame also starts from its last frame (streaming warm start).
        ``"encoder"``: a start per frame from the model's dog encoder (:mod:`estimators.dog_encoder`)
        beside the multi-start's ``encoder_starts`` best (fit option, default 2; 0: the encoder's alone),
        ``refine`` iterations each, the hypotheses combined; ``"window_encoder"``: the same from the
        model's window encoder (:mod:`estimators.window_encoder`), which reads the frames around each
        one: the rows must be consecutive frames of one clip at the encoder's frame rate (30 fps);
        ``"starts"`` or None: the multi-start.
    refine
        With ``init="encoder"`` or ``"window_encoder"``: L-BFGS iterations of the all-latent stage from the encoder's start
        (default :data:`estimators.dog_encoder.DEFAULT_REFINE`, 0; :data:`~estimators.dog_encoder.REFINE_ITERATIONS`
        for an encoder trained with the fit's residual prior, ``DogEncoder.legacy``); 0: the encoder's
        latents, decoded and aligned in closed form, are the answer.
    options
        :class:`FitOptions`; keyword ``overrides`` replace single fields, e.g. ``free="root"``,
        ``loss="squared"``, ``starts=8``, ``rotation="full"``, ``sigma=(0.02, 0.02, 0.04)``.

        ``free``: ``"all"`` (every node's latent, the tree as prior; default), ``"root"`` (root latent
        only), ``"none"`` (the best training pose, rigid transform only: nearest neighbour).

    Returns
    -------
    FitResult

    Raises
    ------
    ValueError
        Wrong shapes or joint count, infinite coordinates, partly-NaN joints, bad confidences, a skeleton
        of another topology than the model's, or no frame with enough visible joints.
    """
    from .dog import DogModel

    t_start = time.perf_counter()
    if not isinstance(model, DogModel):
        model = DogModel.load(model)
    encoder, init, refine = _encoder_option(model, init, refine)
    opt = _resolve_options(options, overrides)
    if opt.sequence and opt.dynamics:
        from .sequence import fit_sequence, whole_clip_fit

        if whole_clip_fit(model, opt.sequence_options):
            check_per_frame_only(opt)
            return fit_sequence(model, joints, confidence, skeleton=skeleton, options=opt, progress=progress)
    _check_unread_sequence_options(opt)
    sk_base = _check_skeleton(model.skeleton, skeleton)
    sk = sk_base
    X, C = _check_input(joints, confidence, sk)
    X, C, filled, seen = completed_input(model, X, C, opt)  # seen: the input before the completion
    W = fitting_weights(X, sk, C, rule=opt.w2_rule, scale=opt.w2_scale)
    visible = (W > 0).sum(-1)
    flagged = visible < opt.min_visible
    if flagged.all():
        raise ValueError(
            f"no frame has at least {opt.min_visible} visible joints with positive weight "
            f"(most: {int(visible.max())}); nothing to fit"
        )
    if model.kind == "poses" and opt.free != "none":
        raise ValueError("a pose library has no latent space: fit it with free='none' (nearest neighbour)")
    shape_model: ShapeModel | None = None
    coeffs = None
    if opt.estimate_shape:
        from skeleton.shape import ShapeModel

        shape_model = getattr(model, "shape_model", None) or ShapeModel.default_dog(sk)
        coeffs = _initial_shape(shape_model, X[~flagged], W[~flagged], sk)
        sk = shape_model.apply(sk, coeffs)
        W = fitting_weights(X, sk, C, rule=opt.w2_rule, scale=opt.w2_scale)
    fitter = Fitter(model, X, W, sk, opt)
    frames = torch.as_tensor(np.flatnonzero(~flagged))
    timings: dict[str, float] = {"completed_points": float(filled)} if opt.completion > 0 else {}
    stages = _stages(model, opt, last_only=encoder is not None)
    if encoder is not None:
        from .encoder_fit import encoder_fit

        if opt.free != "all" or opt.estimate_shape or opt.sequence or model.kind not in ("hgplvm", "flat"):
            raise ValueError("init='encoder' fits an H-GPLVM (or a flat GPLVM) with free='all', without "
                             "estimate_shape or sequence")
        fits = encoder_fit(fitter, stages[-1].decoder, encoder, frames, int(refine or 0), progress, timings)
    else:  # (the shape and the smoothing below are not options of the encoder's fit)
        fits = _fit_frames(fitter, stages, frames, init, progress, timings)
    if shape_model is not None and coeffs is not None:
        for _ in range(opt.shape_rounds):
            coeffs = _refine_shape(fitter, shape_model, fits, frames, coeffs, sk_base)
            sk = shape_model.apply(sk_base, coeffs)
            fitter.body.set_skeleton(sk)
            fits = _fit_frames(fitter, stages, frames, init, progress, timings)
    if opt.smoothness > 0 and opt.sequence and frames.numel() > 1:
        t1 = time.perf_counter()
        fits = _smooth(fitter, fits, frames)
        timings["smooth"] = time.perf_counter() - t1
    res = _result(fitter, fits, X, W, flagged, frames, sk, coeffs, time.perf_counter() - t_start, timings)
    return point_refined(model, res, seen, X, opt, t_start)
