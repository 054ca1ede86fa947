"""The options of :func:`estimators.fitting.fit_to_joints`: :class:`FitOptions` (frozen)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["FitOptions"]


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit_to_joints`. Frozen; pass single fields as keywords to ``fit_to_joints``.

    Defaults were chosen on held-out *training* clips (4 of the 34 MANN training clips, never the test
    clips); see "estimators: fitting and evaluation" in bench/RESULTS.md.

    Model and objective
        ``free``: ``"all"`` every node's latent with the tree as prior / ``"root"`` the root latent only
        (flat GPLVM and PCA: their one latent) / ``"none"`` the best training pose (nearest neighbour).
        ``rotation``: ``"yaw"`` about ``up`` (camera-space up axis; a level camera) or ``"full"``.
        ``sigma``: the data term's noise scale (m; scalar or per camera axis x, y, z; a tuple of three
        positive numbers weighs each axis of a residual by its own inverse variance). The default 0.015 m is
        below the simulated network's noise (20-40 mm): weighing the data four times more than a
        30 mm scale against the prior measured better on held-out training clips (equivalently: prior
        weight 0.25 at 30 mm); ``loss_scale`` 4 puts the robust threshold at 60 mm. ``loss``: ``"squared"``, ``"huber"`` or
        ``"geman_mcclure"`` with threshold ``loss_scale`` (in sigmas). ``prior_weight`` multiplies
        ``-log p(z)``. ``w2_rule`` / ``w2_scale``: see :mod:`estimators.weights`.
        ``adaptive_sigma`` (0: off, the per-axis pass too; default 0.8) / ``adaptive_iter``: the noise scale estimated from the data: after the
        stages, the robust per-axis scale ``s`` of the best hypotheses' residuals at the points of positive
        weight (their median distance / 1.538, a 3D Gaussian's ratio) gives ``sigma' = sigma * clip(
        adaptive_sigma * s / mean(sigma), 0.1, 1)``; where that is below ``sigma`` the last stage runs
        ``adaptive_iter`` more iterations from every hypothesis with ``sigma'`` (clean input: the prior
        weighs less and the body fits tighter; noisy input, ``adaptive_sigma * s >= sigma``: unchanged).
        The reported objective is then the one with ``sigma'``. A ``sigma`` set at the input's own noise
        level is tightened by up to ``adaptive_sigma`` (``0.8 s < sigma``); 0 keeps it as given. One estimate per call: the frames of a call
        share it (a noise level of the network), so they are no longer independent problems where it acts.
        Chosen on held-out training clips (bench/RESULTS.md, "the visible body under a hidden leg"): with the
        simulated network's noise ``0.8 s`` is above sigma (no tightening); on clean joints ``sigma'`` is a
        few mm and both the visible points and a hidden leg come out closer.
        ``adaptive_axes`` (default False, opt-in) / ``adaptive_axes_iter`` (10): ``sigma'`` also takes the per-camera-axis
        ratio of those residuals (``s_a / mean(s_a)``, ``s_a`` their median ``|r_a|`` / 0.6745), at the same
        level: a depth camera's (and the simulated network's) keypoints are worse along the depth axis, and
        inverse-variance weighting per axis is the data's own noise model. Where the level is not tightened
        (noisy input) the pass runs ``adaptive_axes_iter`` iterations, and only if the estimated ratio differs
        from ``sigma``'s by more than 1.2x (``fitting.AXES_TOLERANCE``; isotropic noise: no pass). The robust
        threshold ``loss_scale`` is in units of the per-axis sigma (a Mahalanobis radius), so it stretches
        with the axis. What it does (held-out training clips, bench/RESULTS.md "Per-axis noise"): on the
        protocol's noise it lowers the all and visible errors, about half of that from the ratio itself (the
        same iterations with an isotropic sigma gain half as much), and leaves the hidden leg as it was; a
        longer pass (``adaptive_iter``'s 30) makes a hidden leg worse (it follows the noise on the pelvis's
        few points), and a fixed per-axis ``sigma`` in the main stage moved nothing beyond the seed spread.
        Clean input is unchanged (its pass is the level's). Why it is not the default: its cost, measured on a
        quiet core (bench/RESULTS.md "Quiet-core figures at the end of session 6"): the default multi-start
        runs 2.3x slower with it (95 against 46 objective evaluations per frame, 73 against 166 frames/s) for
        1.0 / 1.1 mm on all / visible joints and none on a hidden leg (+0.4 mm over 3 test seeds), and as the
        whole-clip fit's start it made the hidden leg 2.6 mm worse on training windows.
        ``prior_variance`` / ``variance_floor``: the tree prior's variances (:class:`~estimators.decoding.TreeDecoder`).
        ``missing``: ``"marginal"`` or ``"mode"``, how a leaf that no weighted point depends on enters the
        tree prior of the all-latent stage (``"mode"`` adds its GP's log predictive variance: joint MAP
        over latents and the hidden leaf's columns; see :class:`~estimators.decoding.TreeDecoder`),
        ``"conditional"`` (such a leaf leaves its parent's term and gets the particle conditional of
        :class:`hgplvm.conditional.LeafConditional` given the frame's other leaves, and is moved to its
        particle of largest weight after the pruning) or ``"conditional_mean"`` (the same, and after the
        fit its latent is refitted to the conditional's mean of its decoded training features);
        The default stays ``"marginal"``: on held-out training clips neither conditional choice moved the
        protocol's hidden-leg error beyond the seed spread (the body fit, not the hidden leaf, sets it:
        bench/RESULTS.md, "the particle conditional of a hidden leaf"), at 2-4x the time.
        ``conditional_bandwidth``, ``conditional_hidden_bandwidth`` (0: the same), ``conditional_neighbours``
        (0: every training frame), ``conditional_weights``, ``conditional_adaptive``: the LeafConditional's
        ``bandwidth``, ``hidden_bandwidth``, ``neighbours``, ``weights``, ``adaptive``.
    Starts and hypotheses
        ``candidates`` training poses per frame survive the closed-form pre-alignment; the robustly
        re-aligned best ``starts`` are optimised; after ``prune_iter`` iterations the best ``hypotheses``
        continue. With ``hypotheses > 1`` the result is their combination (``combine``: ``"mean"``
        uniform; ``"softmin"`` weights ``exp(-(f - f_min) / temperature)``; ``"parts"`` softmin for
        visible parts, uniform for unseen ones). ``encoder_starts``: with ``init="encoder"``, this many of
        the multi-start's best starts are refined beside the encoder's start and all are combined as
        hypotheses (0: the encoder's start alone; at most ``starts`` are used). ``encoder_residual``: for an
        encoder that predicts the feature residual (``hgplvm train-encoder --residual``), where the
        refinement (``refine > 0``) starts from it: ``"all"`` columns, only the ``"unseen"`` leaves' (the
        rest start at 0, as the multi-start's), or ``"none"``; the encoder alone (``refine=0``, the default)
        always uses all of it; ``"auto"`` (the default): ``"unseen"`` for an encoder trained without the
        fit's residual prior (``EncoderTrainOptions.residual_prior=0``, the default since session 10), whose
        residual the refinement would first shrink, ``"all"`` for one trained with it (``DogEncoder.legacy``). Measured on
        the 8 held-out training clips of bench/RESULTS.md ("estimators: the dog encoder", sessions 8 and 10;
        10 iterations + 2 starts; the protocol's mean over clips and 3 seeds, all / visible / hidden leg, mm):
        the default ensemble 31.4 / 30.2 / 54.2 from ``"unseen"``, 33.9 / 32.7 / 55.3 from ``"all"``; an
        encoder trained at prior 0.3, from ``"all"``, 30.5 / 29.2 / 53.3. ``encoder_members``: how many of an
        ensemble's networks the fit averages (0: all; 1: the first alone, about twice as fast for 2).
        ``report_objective``: False skips the objective where nothing needs it, the encoder alone
        (``init="encoder"``, ``refine=0``): ``FitResult.objective`` is then NaN for every frame ("not
        computed"; ``flagged`` still says which frames were not fitted) and the call ~15 % cheaper at 120
        frames (the tree prior's internal GP means and the nearest training frame of its reference;
        bench/RESULTS.md "estimators: the dog encoder", session 14); everywhere else the fit minimises the
        objective and reports it regardless. True (the default): reported.
    Optimiser
        ``coarse_iter``: root-only iterations before the all-latent stage (0: start the all-latent stage
        from the training latents of every node); ``fine_iter``: iterations of the main stage;
        ``history``, ``tol``: L-BFGS memory and stopping; ``scale_latents``: optimise latents in units
        of their lengthscales. ``dtype``: poses and FK; ``gp_dtype``: the GP products (float32 measured as
        accurate as float64, and faster).
    Frames and sequences
        ``min_visible``: fewer visible points of positive weight flag the frame. ``sequence``: frames are
        consecutive (neighbour starts); ``smoothness``, ``smooth_iter``: the temporal term and its L-BFGS
        iterations (``smoothness > 0`` needs ``sequence=True``; it is an error without). ``dynamics``: with ``sequence=True`` and a model with learnt dynamics, fit the whole
        clip jointly with them (:mod:`estimators.sequence`; ``sequence_options``: a mapping of
        :class:`~estimators.sequence.SequenceOptions` fields); False: the smoothing above.
        ``estimate_shape``, ``shape_rounds``: fit the bone lengths with the shape model.
        ``temporal_filter``: the answer averaged over time, a Gaussian kernel of this standard deviation in
        frames over the rows (consecutive frames of one clip; :mod:`estimators.temporal_filter`): features,
        latents, rigid transforms and the combined pose (rotations projected back onto SO(3)); the
        objective stays the unfiltered fit's. 0: off (the default). ``completion``: > 0: the rows are
        consecutive frames of one clip at the model's completion network's frame rate, and every missing
        point is first filled by that network (:func:`estimators.completion.complete_clip`) at this
        confidence; the per-frame paths only (the whole-clip fit has ``SequenceOptions.completion``).
        With ``init="encoder"`` and ``temporal_filter`` the fast path for footage. ``input_median``: an odd
        number of frames > 1: each input point first replaced by its running median over the frames where it
        is seen (:func:`estimators.temporal_filter.median_over_time`: single-frame outliers dropped); 0: off.
        ``point_refine``: > 0: the rows are consecutive frames of one clip, the model file has a points network
        (``hgplvm train-encoder --points``), and the answer's pose is moved by this many Gauss-Newton steps onto
        that network's predictions of the seen points and the completion network's of the others, filtered by
        ``temporal_filter`` (:mod:`estimators.point_refine`; ``map_joints``, ``features`` and ``latents`` stay the
        fit's); the per-frame paths only. 0: off.
    """

    free: str = "all"
    rotation: str = "yaw"
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    sigma: float | tuple[float, float, float] = 0.015
    loss: str = "huber"
    loss_scale: float = 4.0
    prior_weight: float = 1.0
    w2_rule: str | Callable[[np.ndarray], np.ndarray] = "literal"
    w2_scale: float = 0.5
    starts: int = 4
    candidates: int = 16
    prune_iter: int = 5
    hypotheses: int = 4
    combine: str = "mean"
    encoder_starts: int = 2
    encoder_residual: str = "auto"
    encoder_members: int = 0
    report_objective: bool = True
    temperature: float = 1.0
    coarse_iter: int = 0
    fine_iter: int = 10
    history: int = 8
    tol: float = 1e-6
    scale_latents: bool = True
    prior_variance: str = "reference"
    variance_floor: float = 0.0
    missing: str = "marginal"
    conditional_bandwidth: float = 2.0
    conditional_hidden_bandwidth: float = 0.0
    conditional_neighbours: int = 0
    conditional_weights: str = "latents"
    conditional_adaptive: bool = False
    residual: float = 4.0
    adaptive_sigma: float = 0.8
    adaptive_iter: int = 30
    adaptive_axes: bool = False
    adaptive_axes_iter: int = 10
    min_visible: int = 6
    sequence: bool = False
    smoothness: float = 0.0
    smooth_iter: int = 50
    dynamics: bool = True
    sequence_options: Any = None
    estimate_shape: bool = False
    shape_rounds: int = 2
    temporal_filter: float = 0.0
    completion: float = 0.0
    input_median: int = 0
    point_refine: int = 0
    dtype: str = "float64"
    gp_dtype: str = "float32"
    chunk: int = 4096
