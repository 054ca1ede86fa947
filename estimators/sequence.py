"""Whole-clip fitting with a learnt dynamics prior: ``fit_to_joints(..., sequence=True)`` on a model whose
H-GPLVM has dynamics (:mod:`hgplvm.dynamics`).

Model
-----
All frames of a clip are fitted jointly. Per frame the objective of :mod:`estimators.fitting` (robust data
term, the tree as the prior of every node's latent); over time

- the learnt GP dynamics of every node that has them: ``-dynamics_weight * log p(x_1..x_T)``, each step's
  predictive density given the training pairs (:meth:`hgplvm.dynamics.GPDynamics.trajectory_log_density`),
  its mean the GP's (second order: from the previous latent and velocity) and its variance fixed during the
  optimisation, so the hot loop costs ``O(T M q)`` for M training pairs: ``dynamics_variance="noise"`` the
  learnt step noise alone, ``"reference"`` plus the GP's predictive variance at the starting trajectory
  (which, for a noisy start far from the training pairs, is the kernel's full output scale: a weak term);
- a slowly varying rigid transform: ``0.5 |t_{k+1} - 2 t_k + t_{k-1}|^2 / accel^2`` on the translation and
  ``0.5 |R_{k+1} - 2 R_k + R_{k-1}|_F^2 / rot_accel^2`` on the rotation (the dog's path through the scene);
- an acceleration prior on the fitted points, ``0.5 |p_{k+1} - 2 p_k + p_{k-1}|^2 / (joint_accel dt^2)^2``,
  against the jitter of what the dynamics do not cover (nodes without dynamics, the feature residual);
- the per-frame path's velocity term on the fitted points, ``0.5 smoothness |(p_{k+1} - p_k) / sigma|^2``
  (``SequenceOptions.smoothness``, or ``FitOptions.smoothness`` when that is positive).

Frames with too few visible joints (per-frame fitting flags and freezes them) are free here: their latents
start from a linear interpolation between the neighbouring fitted frames, and the dynamics and the
transform's smoothness fill them.

Stages: (1) the per-frame fit as the starting point (:func:`sequence_start`: ``SequenceOptions.start``
``"starts"``, the multi-start with neighbour starts and no smoothing, or ``"encoder"``, the model's dog
encoder with ``start_refine`` per-frame iterations);
(2) a joint fit of overlapping windows of ``window`` frames (``SequenceOptions.solver``: Levenberg-Marquardt
on the block-banded Gauss-Newton equations, :mod:`estimators.sequence_lm`, without a dynamics term; else
L-BFGS) (memory ``O(window M)`` whatever the clip's
length): every window starts from the previous window's result where they overlap, and each frame takes
the value of the window in which it lies farthest from an edge.

A model without dynamics falls back to :mod:`estimators.fitting`'s smoothing (``smoothness``), unless
``sequence_options`` give ``dynamics_weight=0`` explicitly: then (an H-GPLVM or flat GPLVM) the whole-clip
fit runs, without a dynamics term.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch

__all__ = ["SequenceOptions", "fit_sequence", "has_dynamics", "sequence_start", "unseen_factors", "whole_clip_fit"]

_DEBUG = bool(os.environ.get("HGPLVM_SEQUENCE_DEBUG"))


@dataclass(frozen=True)
class SequenceOptions:
    """Options of whole-clip fitting (``FitOptions.sequence_options``, a mapping of these fields).

    ``fps``: frame rate of the clip (the step given to the dynamics is ``1 / fps`` in the model's time unit,
    seconds for the dog models). ``dynamics_weight``: multiplies the dynamics' log density. ``accel``:
    scale (m / frame^2) of the translation's second difference; ``rot_accel``: of the rotation's
    (Frobenius, per frame^2). ``window``, ``overlap``: frames per window and shared by consecutive windows.
    ``iters``: per window, L-BFGS iterations (None: 100) or LM linearisations (None: 10).
    ``init``: FitOptions overrides of the per-frame start.
    ``joint_accel``: scale (m / s^2) of the fitted points' accelerations (0: none; None: the solver's
    default, :attr:`window_joint_accel`), a weak
    prior against the jitter of what the dynamics do not cover (nodes without dynamics, the residual).
    The defaults were chosen on windows of training clips (bench/RESULTS.md, "whole-clip fitting with learnt
    dynamics" and "speed and smoothness of the whole-clip fit"); there the learnt dynamics of the 2000-frame
    dog model made every figure worse, so the default ``dynamics_weight`` is 0 (the dynamics' posterior is still
    built; pass a positive weight to use them).
    ``smoothness``: weight of the joints' velocity term in the windows (the per-frame path's
    ``FitOptions.smoothness`` term, which overrides it when positive). 1 and 3 tie on the training windows
    (3: acceleration error 8.3 against 9.1 mm/frame^2, hidden leg 0.3 mm worse, visible 0.1 better); 1 stays
    the default because the hidden-leaf targets (``hidden_prior``) were chosen with it.
    ``dynamics_variance``: the variance of each dynamics step, ``"noise"`` (the learnt step noise) or
    ``"reference"`` (plus the GP's variance at the start; see the module docstring).
    ``start``: the windows' start, ``"starts"`` (the per-frame multi-start), ``"encoder"`` (the model's
    dog encoder, ``fit_to_joints(..., init="encoder", refine=start_refine)``; needs a model file with an
    encoder) or ``"window_encoder"`` (its window encoder, :mod:`estimators.window_encoder`, which reads the
    frames around each one; its frame rate must be ``fps``). ``history``: the windows' L-BFGS memory.
    ``solver``: the windows' optimiser, ``"lbfgs"`` (``iters`` iterations of torch's L-BFGS), ``"lm"``
    (Levenberg-Marquardt on the Gauss-Newton normal equations, block-banded over time,
    :mod:`estimators.sequence_lm`; ``iters`` linearisations at most; no dynamics term) or ``"auto"``
    (default): ``"lm"`` without a dynamics term (``dynamics_weight=0``) on a tree H-GPLVM with RBF kernels
    (:func:`estimators.sequence_lm.lm_supported`), else ``"lbfgs"``. LM was chosen on
    the training windows (bench/RESULTS.md, "a converged window solver").
    ``completion``: the confidence given to the model's completion network's predictions of every missing
    point (:mod:`estimators.completion`: a network that reads the frames within +-1 s of a frame), which
    the fit then treats as observations; 0: off; None (default): the chosen confidence
    (:data:`estimators.completion.DEFAULT_CONFIDENCE`) when the model file has a completion network of
    the clip's frame rate, else off. A leg so filled is no longer hidden, so ``hidden_prior`` and
    ``hidden_temporal`` no longer apply to it.
    ``hidden_temporal``: a factor in [0, 1] on the points' velocity and acceleration terms where the point
    has no data (weight 0) in every frame the term involves (k, k+1; k-1..k+1), e.g. a hidden leg, which
    the temporal terms would otherwise pull towards slow motion (1: the same weight as seen points). 0.3
    was chosen on the training windows, with and without the hidden-leaf targets (bench/RESULTS.md,
    "temporal weights for unseen points").
    """

    fps: float = 30.0
    dynamics_weight: float = 0.0
    accel: float = 0.05
    rot_accel: float = 0.1
    joint_accel: float | None = None
    window: int = 150
    overlap: int = 30
    iters: int | None = None
    smoothness: float = 1.0
    init: tuple[tuple[str, Any], ...] = ()
    dynamics_variance: str = "reference"
    start: str = "starts"
    start_refine: int = 10
    history: int = 20
    hidden_prior: Any = None
    solver: str = "auto"
    hidden_temporal: float = 0.3
    completion: float | None = None

    @property
    def window_iters(self) -> int:
        """``iters``, or the solver's default (L-BFGS 100, LM 10)."""
        return self.iters if self.iters is not None else (10 if self.window_solver == "lm" else 100)

    @property
    def window_joint_accel(self) -> float:
        """``joint_accel``, or the solver's default (L-BFGS 9, LM 6 m/s^2: chosen for each on the training
        windows)."""
        return self.joint_accel if self.joint_accel is not None else (6.0 if self.window_solver == "lm" else 9.0)

    @property
    def window_solver(self) -> str:
        """The windows' optimiser, ``"lbfgs"`` or ``"lm"`` (``solver`` with ``"auto"`` resolved)."""
        if self.solver == "auto":
            return "lm" if self.dynamics_weight == 0 else "lbfgs"
        return self.solver

    @classmethod
    def from_mapping(cls, d: Any) -> SequenceOptions:
        if d is None:
            return cls()
        if isinstance(d, SequenceOptions):  # checked as a mapping is (a bad instance passed unchecked)
            d._check_values()
            d._check_choices()
            return d
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown sequence options {sorted(unknown)}; known: {sorted(names)}")
        d = dict(d)
        if "init" in d and isinstance(d["init"], dict):
            d["init"] = tuple(sorted(d["init"].items()))
        out = cls(**d)
        out._check_values()
        out._check_choices()
        return out

    def _check_values(self) -> None:
        out = self
        for name in ("fps", "dynamics_weight", "accel", "rot_accel", "smoothness", "joint_accel", "hidden_temporal"):
            v = getattr(out, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                                   or not math.isfinite(v)):
                raise ValueError(f"sequence option {name} must be a finite number, got {v!r}")  # NaN passed `< 0`
        for name in ("iters", "window", "overlap"):
            v = getattr(out, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
                raise ValueError(f"sequence option {name} must be an integer, got {v!r}")
        if not (out.fps > 0 and math.isfinite(out.fps)):
            raise ValueError(f"fps must be positive, got {out.fps}")
        if out.dynamics_weight < 0 or not out.accel > 0 or not out.rot_accel > 0:
            raise ValueError("dynamics_weight must be >= 0, accel and rot_accel positive")
        if out.smoothness < 0 or (out.joint_accel is not None and out.joint_accel < 0) or (
                out.iters is not None and out.iters < 1) or not 0 <= out.hidden_temporal <= 1:
            raise ValueError("smoothness and joint_accel must be >= 0, hidden_temporal in [0, 1], iters >= 1 (or None); "
                             f"got {out.smoothness}, {out.joint_accel}, {out.hidden_temporal}, {out.iters}")
        if out.dynamics_variance not in ("noise", "reference"):
            raise ValueError(f"dynamics_variance must be 'noise' or 'reference', got {out.dynamics_variance!r}")
        c = out.completion
        if c is not None and not (isinstance(c, (int, float)) and math.isfinite(c) and c >= 0):
            raise ValueError(f"completion must be a confidence >= 0 (0: off) or None (the model's network "
                             f"when it has one), got {c!r}")

    def _check_choices(self) -> None:
        out = self
        if out.start not in ("starts", "encoder", "window_encoder"):
            raise ValueError(f"start must be 'starts' (the multi-start), 'encoder' or 'window_encoder', got {out.start!r}")
        if isinstance(out.start_refine, bool) or not isinstance(out.start_refine, int) or out.start_refine < 0:
            raise ValueError(f"start_refine must be an integer >= 0, got {out.start_refine!r}")
        if isinstance(out.history, bool) or not isinstance(out.history, int) or out.history < 1:
            raise ValueError(f"history must be an integer >= 1, got {out.history!r}")
        if out.solver not in ("auto", "lbfgs", "lm"):
            raise ValueError(f"solver must be 'auto', 'lbfgs' or 'lm', got {out.solver!r}")
        if out.solver == "lm" and out.dynamics_weight > 0:
            raise ValueError("solver='lm' has no dynamics term: use dynamics_weight=0 or solver='lbfgs'")
        if out.window < 3 or not 0 <= out.overlap < out.window:
            raise ValueError(f"window must be >= 3 and 0 <= overlap < window, got {out.window}, {out.overlap}")


def has_dynamics(model: Any) -> bool:
    """Whether a :class:`~estimators.dog.DogModel`'s prior is an H-GPLVM with learnt dynamics."""
    dyn = getattr(getattr(model, "prior", None), "dynamics", None)
    return dyn is not None and len(dyn) > 0


def whole_clip_fit(model: Any, sequence_options: Any) -> bool:
    """Whether ``fit_to_joints(model, ..., sequence=True, sequence_options=...)`` fits the clip jointly
    (:func:`fit_sequence`): a model with learnt dynamics, or a tree / flat H-GPLVM with ``dynamics_weight``
    0 given (in a mapping; a :class:`SequenceOptions` instance says it by its field, 0 by default); else it
    fits per frame and smooths."""
    if has_dynamics(model):
        return True
    if isinstance(sequence_options, SequenceOptions):  # an instance: its field (dict() of it raised TypeError)
        no_dyn = float(sequence_options.dynamics_weight) == 0.0
    else:
        try:
            no_dyn = sequence_options is not None and float(dict(sequence_options).get("dynamics_weight", 1.0)) == 0.0
        except (TypeError, ValueError):
            return False
    return no_dyn and getattr(model, "kind", None) in ("hgplvm", "flat")


def _windows(T: int, window: int, overlap: int) -> list[tuple[int, int]]:
    if T <= window:
        return [(0, T)]
    step = window - overlap
    starts = list(range(0, T - window, step)) + [T - window]
    return [(s, s + window) for s in dict.fromkeys(starts)]


def _interpolate(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Linear interpolation over time of ``values`` (T, ...) at the rows where ``known`` is False."""
    if known.all() or not known.any():
        return values
    idx = np.flatnonzero(known)
    out = values.copy()
    flat = out.reshape(out.shape[0], -1)
    for c in range(flat.shape[1]):
        flat[:, c] = np.interp(np.arange(out.shape[0]), idx, flat[idx, c])
    return out


def sequence_start(model: Any, joints: Any, confidence: Any = None, *, skeleton: Any = None, options: Any = None,
                   progress: bool = False) -> Any:
    """Stage (1) of :func:`fit_sequence`, the per-frame fit its windows start from: with
    ``SequenceOptions.start="starts"`` the multi-start (``sequence=True``: neighbour starts; no smoothing),
    with ``"encoder"`` the model's dog encoder and ``start_refine`` per-frame iterations
    (``fit_to_joints(..., init="encoder", refine=start_refine)``); ``SequenceOptions.init`` overrides
    FitOptions fields of it (e.g. ``{"starts": 2, "hypotheses": 1}``, ``{"encoder_starts": 0}``).
    Returns its :class:`~estimators.fitting.FitResult`."""
    from . import fitting as F

    opt = options or F.FitOptions()
    so = SequenceOptions.from_mapping(opt.sequence_options)
    init_opt = replace(opt, dynamics=False, smoothness=0.0, sequence=True, sequence_options=None,  # no smoothing
                       **dict(so.init))  # yet; the windows' options are not the per-frame start's
    if so.start in ("encoder", "window_encoder"):
        if so.start == "window_encoder":
            from .window_encoder import window_encoder

            enc = window_encoder(model)
            if enc is not None and abs(enc.fps - so.fps) > 1e-3 * so.fps:
                raise ValueError(f"the window encoder reads frames at {enc.fps:g} fps, the clip is at {so.fps:g} "
                                 "(SequenceOptions.fps): resample the clip or use start='encoder'")
        return F.fit_to_joints(model, joints, confidence, skeleton=skeleton, options=replace(init_opt, sequence=False),
                               init=so.start, refine=so.start_refine, progress=progress)
    return F.fit_to_joints(model, joints, confidence, skeleton=skeleton, options=init_opt, progress=progress)


def fit_sequence(model: Any, joints: Any, confidence: Any = None, *, skeleton: Any = None, options: Any = None,
                 progress: bool = False, start: Any = None) -> Any:
    """Fit a whole clip jointly with the model's learnt dynamics (see the module docstring).

    Parameters and result as :func:`estimators.fitting.fit_to_joints` (which calls this for
    ``sequence=True`` on a model with dynamics); ``options.sequence_options`` holds
    :class:`SequenceOptions` fields. ``FitResult.flagged`` is all False: every frame is fitted.
    ``start``: a per-frame fit of the same clip to start from (what stage 1 would compute; benchmarks
    reuse one across settings).

    Raises
    ------
    ValueError
        Bad input as for per-frame fitting, or a clip in which no joint is visible at all.
    """
    from . import fitting as F
    from .decoding import make_decoder
    from .fit_problem import Fitter
    from .fit_state import FrameFits, Hypotheses
    from .weights import fitting_weights

    t_start = time.perf_counter()
    opt = options or F.FitOptions()
    so = SequenceOptions.from_mapping(opt.sequence_options)
    if so.dynamics_weight > 0 and not has_dynamics(model):
        raise ValueError("fit_sequence with dynamics_weight > 0 needs an H-GPLVM with dynamics (train with "
                         "--dynamics), or dynamics_weight=0")
    if opt.estimate_shape:
        raise ValueError("whole-clip fitting with dynamics does not estimate the shape; fit per frame for that")
    sk = F._check_skeleton(model.skeleton, skeleton)
    X, C = F._check_input(joints, confidence, sk)
    T = X.shape[0]
    W = fitting_weights(X, sk, C, rule=opt.w2_rule, scale=opt.w2_scale)
    X, C, W, filled = _completed(model, X, C, W, sk, opt, so)  # the completion network's points for missing ones
    if not (W > 0).any():
        raise ValueError(f"no joint is visible (positive weight) in any of the clip's {T} frames: "
                         "nothing to fit, the dynamics need at least some frames with data")
    # (1) per-frame start
    t0 = time.perf_counter()
    if start is None:
        start = sequence_start(model, X, C, skeleton=sk, options=opt, progress=progress)
    elif start.joints.shape != X.shape:
        raise ValueError(f"start has joints of shape {start.joints.shape}, the clip {X.shape}")
    timings = {"per_frame": time.perf_counter() - t0, "completed_points": float(filled)}
    known = ~start.flagged
    # (2) joint windows
    prior = model.prior
    fitter = Fitter(model, X, W, sk, opt)
    if opt.free == "none":
        raise ValueError("whole-clip fitting with dynamics needs latents: free='all' or 'root', not 'none'")
    free = "all" if opt.free == "all" and model.kind == "hgplvm" else "root"
    dec = make_decoder(prior, free, prior_variance=opt.prior_variance, dtype=F._DTYPES[opt.gp_dtype],
                       variance_floor=opt.variance_floor, residual=opt.residual)
    z_all = {k: torch.as_tensor(_interpolate(v, known), dtype=fitter.dtype) for k, v in start.latents.items()
             if k in dec.dims}
    if set(z_all) != set(dec.dims):
        raise RuntimeError(f"internal error: per-frame latents {sorted(z_all)} but the decoder needs {sorted(dec.dims)}")
    R_all = torch.as_tensor(start.rotation, dtype=fitter.dtype)
    t_all = torch.as_tensor(_interpolate(start.translation, known), dtype=fitter.dtype)
    dyn = getattr(prior, "dynamics", None) or {}
    posts = {n: prior.dynamics_posterior(n) for n in dyn}
    means = {n: _DynamicsMean(dyn[n], posts[n], F._DTYPES[opt.gp_dtype]) for n in dyn}
    hp = so.hidden_prior  # targets for the hidden leaves over time (estimators.temporal_prior)
    hidden_pen = None if hp is None else hp.penalty_for(model, fitter, dec, z_all)
    out_z = {k: v.clone() for k, v in z_all.items()}
    out_R, out_t = R_all.clone(), t_all.clone()
    out_f = torch.zeros(T, dtype=fitter.dtype)
    margin = np.full(T, -1)
    t1 = time.perf_counter()
    for a, b in _windows(T, so.window, so.overlap):
        zw = {k: out_z[k][a:b].clone() for k in z_all}
        z, R, t, fr = _fit_window(fitter, dec, free, zw, out_R[a:b].clone(), out_t[a:b], torch.arange(a, b),
                                  means, so, hidden_pen)
        # each frame from the window where it is farthest from an edge (the clip's own ends do not count)
        pos = np.arange(a, b)
        m = np.minimum(pos - a if a > 0 else 10**9, (b - 1 - pos) if b < T else 10**9)
        take = m > margin[a:b]
        sel = torch.as_tensor(np.flatnonzero(take))
        margin[a:b] = np.where(take, m, margin[a:b])
        for k in out_z:
            out_z[k][a + sel] = z[k][sel].to(fitter.dtype)
        out_R[a + sel], out_t[a + sel], out_f[a + sel] = R[sel], t[sel], fr[sel].to(out_f.dtype)
    if hp is not None:
        out_z = hp.replace(model, fitter, dec, out_z)
    timings["windows"] = time.perf_counter() - t1
    fits = FrameFits(Hypotheses(out_z, out_R, out_t, out_f), torch.as_tensor(start.start_index, dtype=torch.int64), dec)
    return F._result(fitter, fits, X, W, np.zeros(T, dtype=bool), torch.arange(T), sk, None,
                     time.perf_counter() - t_start, timings)


def _completed(model: Any, X: np.ndarray, C: Any, W: np.ndarray, sk: Any, opt: Any, so: SequenceOptions
               ) -> tuple[np.ndarray, Any, np.ndarray, int]:
    """``SequenceOptions.completion``: the clip's joints, confidences and weights with the missing points
    filled by the model's completion network (:func:`estimators.completion.complete_clip`), and their count."""
    from .completion import complete_clip, completion_confidence
    from .weights import fitting_weights

    conf = completion_confidence(model, so.completion, so.fps)
    if not (conf > 0 and (W > 0).any()):
        return X, C, W, 0
    X, C, filled = complete_clip(model, X, C, conf, opt, so.fps)
    return X, C, fitting_weights(X, sk, C, rule=opt.w2_rule, scale=opt.w2_scale), filled


def _fit_window(fitter: Any, dec: Any, free: str, zw: dict[str, torch.Tensor], R0: torch.Tensor, t0: torch.Tensor,
                frames: torch.Tensor, means: dict[str, _DynamicsMean], so: SequenceOptions, hidden: Any = None):
    """Joint L-BFGS (or ``SequenceOptions.solver="lm"``: :func:`estimators.sequence_lm.lm_window`) of one
    window's latents and transforms; returns (z, R, t, per-frame objective)."""
    from .alignment import sum3
    from .fit_problem import StageProblem
    from .robust import rho
    from .sequence_lm import lm_supported

    if so.solver == "auto" and not lm_supported(dec):  # e.g. PCA, or a kernel without the analytic Jacobian
        so = replace(so, solver="lbfgs")
    dt = 1.0 / so.fps
    n_fr = frames.numel()
    with torch.no_grad():
        dec.set_reference(zw)
    prob = StageProblem(fitter, dec, frames, R0)
    rows = torch.arange(n_fr)
    x = prob.pack(zw, t0).detach().requires_grad_(True)
    with torch.no_grad():
        ref_var = _reference_variances(means, dec.all_latents(zw), so, fitter.dtype)

    y, w = fitter.y[frames], fitter.w[frames]
    opt = fitter.opt
    smooth = opt.smoothness if opt.smoothness > 0 else so.smoothness
    ja = so.window_joint_accel
    vf, af = unseen_factors(w, so.hidden_temporal)

    def per_frame_zrt(z: dict, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-frame objective of estimators.fitting (data + tree prior) and the camera-space points."""
        d = prob.decoder.subset(rows)
        feat = d.features(z)
        cam = fitter.body.points(feat) @ R.transpose(-1, -2) + t[:, None, :]
        res = (cam - y) / fitter.sigma
        data = (w * rho(sum3(res * res), opt.loss, opt.loss_scale)).sum(-1)
        if hidden is not None:  # SequenceOptions.hidden_prior's targets
            data = data + hidden(feat, frames)
        return data + opt.prior_weight * d.neg_log_prior(z), cam

    def per_frame(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict, torch.Tensor, torch.Tensor]:
        z, R, t = prob.unpack(v, rows)
        return (*per_frame_zrt(z, R, t), z, R, t)

    def objective_zrt(z: dict, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        f, cam = per_frame_zrt(z, R, t)
        total = f.sum()
        if n_fr >= 2 and smooth > 0:  # the per-frame path's smoothing term
            vel = (cam[1:] - cam[:-1]) / fitter.sigma
            total = total + 0.5 * smooth * (sum3(vel * vel) * (1.0 if vf is None else vf)).sum()
        if n_fr >= 3 and ja > 0:
            acc = cam[2:] - 2 * cam[1:-1] + cam[:-2]
            total = total + 0.5 * (sum3(acc * acc) * (1.0 if af is None else af)).sum() / (ja * dt * dt) ** 2
        lat = dec.all_latents(z) if free == "root" else z
        for n in ref_var:
            total = total - so.dynamics_weight * _dyn_logp(means[n], lat[n].to(fitter.dtype), dt, ref_var[n])
        if n_fr >= 3:
            acc_t = t[2:] - 2 * t[1:-1] + t[:-2]
            acc_R = R[2:] - 2 * R[1:-1] + R[:-2]
            total = total + 0.5 * (acc_t * acc_t).sum() / so.accel**2 + 0.5 * (acc_R * acc_R).sum() / so.rot_accel**2
        return total

    def objective(v: torch.Tensor) -> torch.Tensor:
        return objective_zrt(*prob.unpack(v, rows))

    if so.window_solver == "lm":
        from .sequence_lm import WindowTerms, lm_window

        terms = WindowTerms(prob, frames, smooth, ja, so.accel, so.rot_accel, dt, hidden, vf, af)
        with torch.no_grad():
            z, R, t = prob.unpack(x.detach(), rows)
            z, R, t = lm_window(terms, objective_zrt, z, R, t, iters=so.window_iters)
            return z, R, t, per_frame_zrt(z, R, t)[0]

    lbfgs = torch.optim.LBFGS([x], lr=1.0, max_iter=so.window_iters, max_eval=int(so.window_iters * 1.5),
                              history_size=so.history, line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure() -> torch.Tensor:
        lbfgs.zero_grad()
        loss = objective(x)
        loss.backward()
        return loss

    with torch.no_grad():
        f0 = float(objective(x.detach()))
    lbfgs.step(closure)
    with torch.no_grad():
        f1 = float(objective(x.detach()))
        if _DEBUG:
            print(f"window {int(frames[0])}-{int(frames[-1])}: objective {f0:.1f} -> {f1:.1f}")
        xs = x.detach() if math.isfinite(f1) and f1 <= f0 else prob.pack(zw, t0)
        f, _, z, R, t = per_frame(xs)
        return z, R, t, f


def unseen_factors(w: torch.Tensor, factor: float) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Per-term factors of the points' temporal terms (``SequenceOptions.hidden_temporal``): for weights
    ``w`` (T, P), the velocity terms' (T-1, P) and the acceleration terms' (T-2, P), ``factor`` where the
    point's weight is 0 in every frame of the term, else 1; (None, None) for ``factor == 1``."""
    if factor == 1:
        return None, None
    off = w == 0
    one = torch.ones((), dtype=w.dtype)
    vel = torch.where(off[1:] & off[:-1], factor * one, one)
    acc = torch.where(off[2:] & off[1:-1] & off[:-2], factor * one, one)
    return vel, acc


def _reference_variances(means: dict[str, _DynamicsMean], lat0: dict[str, torch.Tensor], so: SequenceOptions,
                         dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Each dynamics node's step variance held fixed in a window (``SequenceOptions.dynamics_variance``) at
    the window's start latents ``lat0``; none for ``dynamics_weight=0`` (no dynamics term at all)."""
    ref_var, dt = {}, 1.0 / so.fps
    for n, mf in means.items() if so.dynamics_weight > 0 else ():
        n_fr = lat0[n].shape[0]
        if n_fr > mf.order and so.dynamics_variance == "reference":
            _, ref_var[n] = mf.dyn.predict(mf.post, _inputs(lat0[n].to(mf.post.Z.dtype), mf.order, dt)[0])
        elif n_fr > mf.order:
            ref_var[n] = torch.zeros(n_fr - mf.order, dtype=dtype)
    return ref_var


class _DynamicsMean:
    """The mean velocity of an RBF + linear dynamics GP as two matrix products (no gpytorch dispatch in the
    hot loop), computed in ``dtype`` (the fit's GP dtype; float32 by default) and returned in the input's
    dtype; checked against :meth:`hgplvm.dynamics.GPDynamics.predict` in the tests."""

    def __init__(self, dyn: Any, post: Any, dtype: torch.dtype) -> None:
        rbf, lin = dyn.kernel.kernels
        with torch.no_grad():
            ls = rbf.base_kernel.lengthscale.detach().reshape(-1).double()
            Z = post.Z.double()
            self.dtype = dtype
            self.ls = ls.to(dtype)
            self.os = float(rbf.outputscale.detach())
            self.Zs = (Z / ls).to(dtype)
            self.Z2 = (self.Zs * self.Zs).sum(-1)
            self.Zl = (Z * lin.variance.detach().reshape(-1).double()).to(dtype)
            self.alpha = post.alpha.to(dtype)
        self.order, self.noise = dyn.order, float(dyn.noise.detach())
        self.dyn, self.post = dyn, post

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        zz = z.to(self.dtype)
        zs = zz / self.ls
        d2 = (zs * zs).sum(-1, keepdim=True) - 2 * zs @ self.Zs.T + self.Z2
        K = self.os * torch.exp(-0.5 * d2.clamp_min(0.0)) + zz @ self.Zl.T
        return (K @ self.alpha).to(z.dtype)


def _inputs(x: torch.Tensor, order: int, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """GP inputs (T - order, order q) and velocities (T - order, q) of a trajectory x (T, q)."""
    xp = x[order - 1:-1]
    z = xp if order == 1 else torch.cat([xp, (xp - x[:-2]) / dt], -1)
    return z, (x[order:] - xp) / dt


def _dyn_logp(mean_fn: _DynamicsMean, x: torch.Tensor, dt: float, ref_var: torch.Tensor) -> torch.Tensor:
    """Trajectory log density with the GP's variance held at the reference (``ref_var`` per step)."""
    if x.shape[0] < mean_fn.order + 1:
        return torch.zeros((), dtype=x.dtype)
    z, v = _inputs(x, mean_fn.order, dt)
    s2 = ref_var.to(x.dtype) + mean_fn.noise / dt
    q = x.shape[-1]
    r2 = (v - mean_fn(z)).pow(2).sum(-1)
    return (-0.5 * (r2 / s2 + q * torch.log(2 * math.pi * s2)) - q * math.log(dt)).sum()
