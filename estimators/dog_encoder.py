"""The dog encoder: noisy, partly missing 3D joints -> every node latent of a dog H-GPLVM, in one pass.

Amortised inference for :func:`estimators.fitting.fit_to_joints` (``init="encoder"``). A frame is first
*canonicalised*: the model's mean pose (the template, the mean of its training poses) is aligned to the
frame's visible points in closed form (weighted yaw about the camera's up axis and translation, the
alignment the multi-start path uses, re-weighted three times by the robust loss), and the frame is mapped
into the template's frame. An MLP (:class:`hgplvm.encoder.LatentEncoder`) reads the canonical points and
their visibility and predicts all node latents. The fit decodes them, aligns the decoded pose to the frame
the same way, and optionally refines latents and rigid transform by ``refine`` L-BFGS iterations of the
all-latent objective: from the encoder's start alone, or (fit option ``encoder_starts``, default 2) beside
the multi-start's best starts, the frame's hypotheses then combined as in the multi-start.

Training (:func:`train_dog_encoder`): training poses (the model's own training frames, whose latents
are known, and optionally every k-th frame of the training clips) go through the public protocol's
simulated network (:func:`estimators.simulate.simulate_network`: random yaw and translation, 20/20/40 mm
noise, 5 % outliers, one leg missing in 30 % of frames) several times and are canonicalised like a test
frame; the MLP first regresses the latents of the model's frames (with ``fit_targets`` also the multi-start
fit's latents of every clean extra pose), then is trained on the decoded pose (GP means and forward
kinematics, closed-form aligned to the true joints) of all poses, through
:func:`hgplvm.encoder.train_encoder`'s loss hook (:func:`pose_loss`); by default (``online``) stage 2
draws every batch afresh (:func:`online_samples`) from every frame of the training clips, since it needs
no latent targets, optionally with left-right mirrored poses (:func:`mirror_points`). With ``heads = K > 1`` the network
gives K latent hypotheses per frame, trained min-over-K, and the fit keeps the one whose decoded pose has
the lowest robust data term. No test clip is involved.

The network is stored in the model file as the encoder ``"dog_joints"`` (:mod:`hgplvm.encoder`), with the
template and the number of points in its JSON config; the further members of an ensemble (networks trained
alike from other seeds, by default one on the squared joint error and one on the joint distance) as
``"dog_joints_1"``, ...; the fit decodes each member's latents and averages the features. Since session 10 the
encoder alone (``refine=0``, the ensemble averaged) is the fit's default with an encoder.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from hgplvm.encoder import (
    LatentEncoder,
    attach_encoder,
    detach_encoder,
    get_encoder,
    latent_loss,
    latent_loss_weights,
    train_encoder,
)

from ._option_checks import check_fields
from .alignment import pair_products, sum3, yaw_align_pairs, yaw_fit_products, yaw_rotation
from .encoder_samples import (
    _canonical_samples,
    _noise_model,
    _simulate_samples,
    _training_points,
    mirror_pairs,
    mirror_points,
    online_samples,
)
from .robust import irls_weight
from .simulate import NOISE_PRESETS, NoiseModel

__all__ = ["DogEncoder", "EncoderTrainOptions", "ENCODER_NAME", "member_name", "DEFAULT_REFINE", "REFINE_ITERATIONS",
           "DEFAULT_MEMBERS", "train_dog_encoder", "dog_encoder", "robust_yaw_align", "template_alignments", "pose_loss",
           "online_samples", "mirror_pairs", "mirror_points"]

#: Name of the dog encoder in a model file; further members of an ensemble are ``dog_joints_1``, ...
ENCODER_NAME = "dog_joints"
_KIND = "dog_joints_canonical"
#: Refinement iterations of ``fit_to_joints(init="encoder")`` by default: 0, the encoder alone (since session
#: 10; an encoder trained with the fit's residual prior, :attr:`DogEncoder.legacy`, keeps
#: :data:`REFINE_ITERATIONS`). On the validation split (the 8 training clips a model was trained without, the protocol's mean over
#: clips and 3 seeds) the default encoder (residual prior 0, an ensemble of 2) alone is within 0.2 / 0.5 mm of
#: the multi-start on all / visible joints and 6 mm better on the hidden leg, at 20-40x its speed; 10
#: iterations beside 2 starts (:data:`REFINE_ITERATIONS`) are no better there (bench/RESULTS.md "estimators:
#: the dog encoder", session 10).
DEFAULT_REFINE = 0
#: Networks of the dog encoder's ensemble that ``hgplvm train-encoder`` (and ``hgplvm train --encoder``) trains:
#: 2, one on the squared joint error and one on the joint distance (:func:`train_encoder_into`'s ``alternate``).
#: On the validation split their average is 0.6 / 0.6 mm better on all / visible joints than either alone, and
#: 0.4 / 0.4 mm better than two squared-error members from two seeds (bench/RESULTS.md, session 10).
DEFAULT_MEMBERS = 2
#: The refinement of the harness's ``encoder_refine`` method and of ``hgplvm fit --refine`` users: 10 L-BFGS
#: iterations of the encoder's start beside the multi-start's ``encoder_starts`` best.
REFINE_ITERATIONS = 10
#: The fast setting (``hgplvm fit --fast``, the harnesses' ``encoder_fast``): the encoder alone from the first
#: network of the ensemble, without the reported objective (``FitResult.objective`` NaN): ~2x the ensemble's
#: frames/s at 0.3-0.5 mm more error (bench/RESULTS.md "estimators: the dog encoder", sessions 10 and 14).
FAST_OPTIONS: dict[str, Any] = {"init": "encoder", "refine": 0, "encoder_members": 1, "report_objective": False}


def member_name(k: int) -> str:
    """The model-file name of the ``k``-th member of the dog encoder's ensemble (0: :data:`ENCODER_NAME`)."""
    return ENCODER_NAME if k == 0 else f"{ENCODER_NAME}_{k}"


def robust_yaw_align(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor, u: torch.Tensor, sigma: torch.Tensor,
                     loss: str, c: float, rounds: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation about ``u`` and translation with ``q R^T + t ~ a``, IRLS-weighted by the robust loss.

    a, q (B, P, 3) (q with up = u), w (B, P) >= 0. Returns R (B, 3, 3), t (B, 3).
    """
    ww = w
    Z = pair_products(a, q)
    for r in range(rounds):
        R, t = yaw_fit_products(Z, ww, u)
        if r + 1 < rounds:
            res = (q @ R.transpose(-1, -2) + t[..., None, :] - a) / sigma
            ww = w * irls_weight(sum3(res * res), loss, c)
    return R, t


def template_alignments(template: torch.Tensor, a: torch.Tensor, w: torch.Tensor, u: torch.Tensor, U: torch.Tensor,
                        sigma: torch.Tensor, loss: str = "huber", c: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Each frame's template -> camera rotation (B, 3, 3) and translation (B, 3): the template (N, 3) (model
    frame; its first P points) aligned in yaw about ``u`` and translation to the frames' points ``a`` (B, P, 3)
    with weights ``w`` (B, P) by :func:`robust_yaw_align` (``U``: the model frame -> the up-axis frame). The
    canonicalisation of every encoder that reads joints (:class:`DogEncoder`, the window encoder, the
    completion network)."""
    B, P = w.shape
    if P > template.shape[0]:
        raise ValueError(f"the encoder reads {template.shape[0]} points, got {P}")
    Tq = template[:P].to(a.dtype) @ U.T
    R, t = robust_yaw_align(a, w, Tq.expand(B, P, 3), u, sigma, loss, c)
    return R @ U, t


class DogEncoder:
    """A trained dog encoder bound to its model (see the module docstring).

    Parameters
    ----------
    net
        The :class:`~hgplvm.encoder.LatentEncoder` (kind ``"dog_joints_canonical"``).
    members
        Further networks of an ensemble (the same inputs and outputs, trained alike from other seeds:
        ``hgplvm train-encoder --add-member``); the fit averages the members' decoded features
        (:func:`estimators.encoder_fit.encoder_fit`).
    residual_prior
        Stage 2's residual prior of the first network where its own record lacks it (files of sessions 8-9
        note it in the model's info only); None: unknown.
    """

    def __init__(self, net: LatentEncoder, members: Sequence[LatentEncoder] = (),
                 residual_prior: float | None = None) -> None:
        if net.kind != _KIND:
            raise ValueError(f"not a dog-joints encoder (kind {net.kind!r})")
        self.net = net
        self.num_points = int(net.extra["num_points"])
        self.template = torch.tensor(net.extra["template"], dtype=torch.float64)  # (P, 3), model frame
        for k, m in enumerate(members, 1):
            _check_member(net, m, member_name(k))
        self.members = list(members)
        #: stage 2's residual prior of the (first) network, None where nothing says (before session 8)
        rp = net.extra.get("training", {}).get("residual_prior", residual_prior)
        self.residual_prior: float | None = None if rp is None else float(rp)

    @property
    def legacy(self) -> bool:
        """Trained with the fit's residual prior (or before it was recorded): the refined fit, not the encoder
        alone, is its best answer (the fit's defaults for it: ``refine`` :data:`REFINE_ITERATIONS`,
        ``encoder_residual="all"``; bench/RESULTS.md "estimators: the dog encoder", session 10)."""
        return self.residual_prior is None or self.residual_prior > 0

    def canonicalise(self, a: torch.Tensor, w: torch.Tensor, u: torch.Tensor, U: torch.Tensor, sigma: torch.Tensor,
                     loss: str = "huber", c: float = 4.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Frames a (B, P, 3) (0 where missing) with weights w (B, P) -> canonical points (B, P, 3) in the
        template's (model) frame, and the template's rotation (B, 3, 3) and translation (B, 3) model ->
        camera. P may be the skeleton's joints only; the end sites are then missing."""
        R, t = template_alignments(self.template, a, w, u, U, sigma, loss, c)
        canon = (a - t[:, None]) @ R  # R^T (a - t), row vectors
        return canon, R, t

    def clip_heads(self, a: torch.Tensor, w: torch.Tensor, frames: torch.Tensor, u: torch.Tensor, U: torch.Tensor,
                   sigma: torch.Tensor, loss: str = "huber", c: float = 4.0) -> dict[str, torch.Tensor]:
        """Every head's outputs (B, K, q) at ``frames`` of points ``a`` (T, P, 3) with weights ``w`` (T, P),
        each frame on its own (the interface :class:`~estimators.window_encoder.WindowEncoder` shares)."""
        a, w = a[frames].double(), w[frames].double()
        canon, _, _ = self.canonicalise(a, w, u.double(), U.double(), sigma.double(), loss, c)
        return self.latent_heads(canon, w > 0)

    @property
    def heads(self) -> int:
        """Hypotheses per frame (K latent sets; the fit keeps the one its data term prefers)."""
        return self.net.heads

    def latents(self, canon: torch.Tensor, visible: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every node's latent (B, q) from canonical points (B, P, 3) and visibility (B, P) bool (the first
        head; :meth:`latent_heads` gives all)."""
        return {k: v[:, 0] for k, v in self.latent_heads(canon, visible).items()}

    def member_clip_heads(self, a: torch.Tensor, w: torch.Tensor, frames: torch.Tensor, u: torch.Tensor,
                          U: torch.Tensor, sigma: torch.Tensor, loss: str = "huber", c: float = 4.0,
                          count: int = 0) -> list[dict[str, torch.Tensor]]:
        """:meth:`clip_heads` of every network of the ensemble (the first ``count``; 0: all), the first's first
        (one canonicalisation)."""
        a, w = a[frames].double(), w[frames].double()
        canon, _, _ = self.canonicalise(a, w, u.double(), U.double(), sigma.double(), loss, c)
        nets = [self.net, *self.members]
        return [self.latent_heads(canon, w > 0, net) for net in (nets[:count] if count > 0 else nets)]

    def latent_heads(self, canon: torch.Tensor, visible: torch.Tensor, net: LatentEncoder | None = None
                     ) -> dict[str, torch.Tensor]:
        """Every head's latents (B, K, q) from canonical points (B, P, 3) and visibility (B, P) bool (``net``:
        a member of the ensemble; default the first)."""
        net = self.net if net is None else net
        B, P = visible.shape
        if canon.shape != (B, P, 3):
            raise ValueError(f"canonical points must be (B, P, 3) = {(B, P, 3)}, got {tuple(canon.shape)}")
        if P < self.num_points:
            canon = torch.cat([canon, canon.new_zeros(B, self.num_points - P, 3)], 1)
            visible = torch.cat([visible, visible.new_zeros(B, self.num_points - P)], 1)
        x = canon.reshape(B, -1)
        m = visible[..., None].expand(B, self.num_points, 3).reshape(B, -1)
        with torch.no_grad():
            flat = net.forward_heads(x, m).to(canon.dtype)
        return dict(zip([n for n, _ in net.outputs], torch.split(flat, [q for _, q in net.outputs], -1),
                        strict=True))


def _check_member(first: LatentEncoder, other: LatentEncoder, name: str) -> None:
    if (other.kind != first.kind or other.outputs != first.outputs or other.num_inputs != first.num_inputs
            or other.extra.get("template") != first.extra.get("template")):
        raise ValueError(f"encoder {name!r} is not a member of the dog encoder's ensemble: its kind, points, "
                         "template or outputs differ from the first member's")


def dog_encoder(model: Any) -> DogEncoder | None:
    """The dog encoder of a :class:`~estimators.dog.DogModel` (or its prior), or None; with the members of
    its ensemble (``dog_joints_1``, ... in the file) when it has more than one."""
    prior = getattr(model, "prior", model)
    net = get_encoder(prior, ENCODER_NAME) if hasattr(prior, "nodes") else None
    if net is None:
        return None
    members: list[LatentEncoder] = []
    while (m := get_encoder(prior, member_name(len(members) + 1))) is not None:
        members.append(m)
    info = (getattr(model, "info", None) or {}).get("encoder", {})  # files of sessions 8-9 note the prior here only
    return DogEncoder(net, members, info.get("residual_prior"))


def _attach_member(prior: Any, net: LatentEncoder, add: bool) -> int:
    """Keep ``net`` on ``prior``: as the next member of the existing ensemble (``add``), or as the dog encoder
    itself, dropping the members of the one it replaces. Returns its index in the ensemble."""
    if not add:
        attach_encoder(prior, net, ENCODER_NAME)
        k = 1
        while detach_encoder(prior, member_name(k)) is not None:
            k += 1
        return 0
    enc = dog_encoder(prior)
    if enc is None:
        raise ValueError("add_member: the model has no dog encoder to add a member to (train one first)")
    k = 1 + len(enc.members)
    _check_member(enc.net, net, member_name(k))
    attach_encoder(prior, net, member_name(k))
    return k


@dataclass(frozen=True)
class EncoderTrainOptions:
    """How :func:`train_dog_encoder` trains (the network, the simulated data, the two stages).

    Attributes
    ----------
    hidden
        Hidden layer widths of the MLP.
    draws
        Simulated network outputs per pose.
    steps, batch, lr
        Stage 1 (latent regression): Adam steps, batch size, learning rate.
    tune_steps, tune_batch, tune_lr
        Stage 2 (decoded pose through the GP means and forward kinematics): the same.
    noise
        The simulated network (a :data:`~estimators.simulate.NOISE_PRESETS` name or a
        :class:`~estimators.simulate.NoiseModel`; default the public protocol's).
    every
        Every ``every``-th frame of the extra ``motions``.
    seed
        Seed of the simulation and of the network's initialisation.
    heads
        K latent hypotheses per frame (min-over-K losses in both stages; the fit keeps the head whose
        decoded pose its robust data term prefers).
    fit_targets
        Stage 1 also regresses the latents of the extra ``motions`` poses: the multi-start fit of each
        clean pose (all points visible, :func:`~estimators.fitting.fit_to_joints`'s default); otherwise
        stage 1 sees the model's own frames only.
    online
        Stage 2 simulates every batch afresh (the same simulated network, a new draw each time: no sample
        is seen twice) from its pose pool, instead of training on the ``draws`` simulations made once
        (``online=False``: the session-5 recipe; stage 1 always uses those).
    tune_every
        With ``online``, stage 2's pose pool is the model's frames and every ``tune_every``-th frame of
        the extra ``motions`` (stage 2 needs no latent targets: default 1, every frame); another value
        without ``online`` is an error (stage 2 then trains on stage 1's every ``every``-th frame).
    mirror
        With ``online`` (an error without it), half of stage 2's poses are mirrored left-right
        (:func:`mirror_points`: a vertical plane, left and right points swapped) before the simulation.
    weight_decay
        AdamW's decoupled weight decay in stage 2.
    residual
        The network also predicts the feature residual (the decoder's ``"residual"`` group, ``D`` values in
        standardised units, :class:`~estimators.decoding.TreeDecoder`'s ``residual``): the decoded pose is
        the GP means plus it, so the encoder's pose can leave the mean manifold as the refined fit's can.
        Its outputs start at zero and are trained in stage 2 only (stage 1 has no residual targets), scaled
        by each leaf GP's noise standard deviation. The fit starts from it where its decoder has a residual
        (``FitOptions.residual > 0``, the default) and drops it otherwise.
    residual_prior
        With ``residual`` (> 0 without it: an error, as a file would record it): the weight of the fit's residual
        prior in stage 2's loss (:func:`pose_loss`; 1 = the fit's balance of data and residual prior). Without it
        (0) the predicted residual is larger than the fit's prior allows and a refinement from it first shrinks it.
    pose_metric
        Stage 2's per-point error: ``"squared"`` (the mean squared joint error) or ``"distance"`` (the mean
        joint distance, the MPJPE itself: the conditional median rather than the mean where the pose is
        ambiguous, e.g. a hidden leg).
    clean_fraction
        With ``online`` (not 0.5 without it: an error): the fraction of stage 2's samples simulated without noise
        and outliers (:func:`~estimators.encoder_samples.exact_points`: the rigid transform and the occlusion
        kept), so that the encoder also sees exact points where a detector is exact (default 0.5, session 11).

    Notes
    -----
    ``residual=True`` is the default since session 8 and ``residual_prior=0`` since session 10, chosen on the 8
    training clips a model was trained without. Session 8 chose 0.3 for the refined fit (10 iterations beside 2
    multi-start starts: 30.9 / 29.5 / 57.4 mm all / visible / hidden leg, pooled over the frames); session 10
    scored by the protocol's mean over clips and 3 seeds and made the encoder alone the fit's default, for which
    prior 0 is far better: the encoder alone 31.7 / 30.7 / 50.0 at prior 0, 34.8 / 33.9 / 52.3 at prior 0.3 and
    36.1 / 35.1 / 53.5 at prior 1, against the multi-start's 30.9 / 29.6 / 55.1; an ensemble of a squared-error
    and a distance member, as :data:`DEFAULT_MEMBERS` says, 31.1 / 30.1 / 49.2 (bench/RESULTS.md "estimators: the
    dog encoder", session 10). ``clean_fraction=0.5`` since session 11 (the same split, one network, prior 0): the
    protocol's noise 31.8 / 30.9 / 49.1 (0.25: 31.8 / 30.8 / 49.3; 0: 31.7 / 30.7 / 50.0), exact points with a leg
    hidden in every frame 21.5 / 18.4 / 37.0 (0.25: 22.5 / 19.4 / 37.7; 0: 23.5 / 20.3 / 39.3).

    The defaults are the recipe chosen on the validation split of the training clips (bench/RESULTS.md, "the
    dog encoder": session 5's E4 network and stage 1, session 6's stage 2 online on every frame for 16000
    steps, session 8's residual head; about 13-25 minutes of one core with the 34 training clips).
    """

    hidden: Sequence[int] = (512, 512, 512)
    draws: int = 8
    steps: int = 3000
    tune_steps: int = 16000
    batch: int = 256
    tune_batch: int = 128
    lr: float = 1e-3
    tune_lr: float = 1e-3
    noise: NoiseModel | str = "default"
    every: int = 10
    seed: int = 0
    heads: int = 1
    fit_targets: bool = True
    online: bool = True
    tune_every: int = 1
    mirror: bool = False
    weight_decay: float = 0.0
    residual: bool = True
    residual_prior: float = 0.0
    pose_metric: str = "squared"
    clean_fraction: float = 0.5

    def __post_init__(self) -> None:
        check_fields(self, {"draws": 1, "steps": 1, "batch": 1, "tune_batch": 1, "every": 1, "heads": 1, "tune_steps": 0,
                             "tune_every": 1}, ("lr", "tune_lr"), ("residual_prior", "weight_decay"), ("hidden",),
                      ("fit_targets", "online", "mirror", "residual"))
        if not (isinstance(self.noise, NoiseModel) or (isinstance(self.noise, str) and self.noise in NOISE_PRESETS)):
            raise ValueError(f"EncoderTrainOptions.noise must be a NoiseModel or one of {list(NOISE_PRESETS)}, got {self.noise!r}")
        if self.pose_metric not in POSE_METRICS:
            raise ValueError(f"EncoderTrainOptions.pose_metric must be one of {POSE_METRICS}, got {self.pose_metric!r}")
        if not (isinstance(cf := self.clean_fraction, (int, float)) and not isinstance(cf, bool) and 0.0 <= cf <= 1.0):
            raise ValueError(f"EncoderTrainOptions.clean_fraction must be in [0, 1], got {self.clean_fraction!r}")
        for name, need in (("mirror", "online"), ("tune_every", "online"), ("clean_fraction", "online"), ("residual_prior", "residual")):
            if not getattr(self, need) and getattr(self, name) != type(self).__dataclass_fields__[name].default:
                raise ValueError(f"EncoderTrainOptions.{name} needs {need}=True, got {getattr(self, name)!r}")


def train_dog_encoder(
    dm: Any,
    options: EncoderTrainOptions | None = None,
    *,
    rows: Any = None,
    motions: Sequence[Any] = (),
    attach: bool = True,
    add_member: bool = False,
    progress: bool = False,
    start: DogEncoder | None = None,
    **fields: Any,
) -> tuple[DogEncoder, dict[str, Any]]:
    """Train the dog encoder of a :class:`~estimators.dog.DogModel` (an H-GPLVM prior).

    Two stages on simulated network outputs (the data set: ``draws`` per pose, made once):

    1. ``steps`` Adam steps regressing the latents of the model's own training frames (squared error in
       units of each node's lengthscales);
    2. ``tune_steps`` steps on the decoded pose: the predicted latents go through the GP means and forward
       kinematics, the pose is aligned to the true canonical joints in closed form (yaw and translation)
       and the loss is the mean squared joint error. This stage also uses the poses of ``motions``
       (every ``every``-th frame, or with ``online`` every ``tune_every``-th simulated afresh per batch;
       training clips only), whose latents are unknown: the inverse map from
       poses to latents is not smooth where the GPLVM folded its latent space, and a decoded-pose loss
       lets the network pick any latent that decodes to the pose.

    Parameters
    ----------
    dm
        The trained dog model.
    options
        How to train (:class:`EncoderTrainOptions`); ``**fields`` (its fields as keywords, e.g.
        ``steps=800``) replace those of ``options``.
    rows
        Training frames (indices into the model's) to use; default all (a validation study leaves out
        the frames of its validation clips).
    attach
        Keep it on the model (``dm.prior``) under :data:`ENCODER_NAME`, so that ``dm.save`` stores it (an
        ensemble's other members are dropped).
    add_member
        With ``attach``: keep it as one more member of the model's existing encoder's ensemble instead
        (train it from another ``seed``); the fit averages the members' decoded features.
    start
        A trained encoder of this model to continue from (a copy): stage 1 is skipped and stage 2 trains
        it (a study varying stage 2 over one stage 1).

    Returns
    -------
    (DogEncoder, record) with ``record["seconds"]`` the training time (simulation included).
    """

    bad = sorted(set(fields) - set(EncoderTrainOptions.__dataclass_fields__))
    if bad:
        raise TypeError(f"train_dog_encoder() got unexpected keyword arguments {bad}")
    o = replace(options or EncoderTrainOptions(), **fields)
    prior = dm.prior
    if not hasattr(prior, "nodes"):
        raise ValueError(f"a dog encoder needs an H-GPLVM prior, this model is {dm.kind!r}")
    noise = _noise_model(o.noise)
    t0 = time.perf_counter()
    rng = np.random.default_rng(o.seed)
    torch.manual_seed(o.seed)
    pts = _training_points(dm)  # (N, P, 3)
    template = (pts - pts.mean(1, keepdim=True)).mean(0)  # (P, 3) mean pose, centred
    use = np.arange(pts.shape[0]) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    if use.size == 0 or use.min() < 0 or use.max() >= pts.shape[0]:
        raise ValueError(f"rows must be indices of the model's {pts.shape[0]} training frames")
    names = list(prior.nodes)
    net = _initial_net(prior, names, template, o, noise, start)
    enc = DogEncoder(net)
    own_poses = pts.numpy()[use]
    poses = own_poses
    if motions:
        poses = np.concatenate([poses] + [m.subsample(o.every).positions(include_end_sites=True) for m in motions])
    X, W, idx, G = _simulate_samples(dm, poses, o.draws, noise, rng)
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    Xc, Mc, Tc = _canonical_samples(enc, X, W, G, u)
    sim_seconds = time.perf_counter() - t0
    # stage 1: latents of the model's own frames (and, with fit_targets, the fitted latents of the others)
    fit_seconds = 0.0
    own = torch.as_tensor(np.flatnonzero(idx < (use.size if start is not None or not o.fit_targets
                                                 else poses.shape[0])))
    rec: dict[str, Any] = {"loss": None, "steps": 0}
    if start is None:
        Z, weights, fit_seconds = _stage_one_targets(dm, names, use, poses, o.fit_targets, o.residual)
        Zs = Z[torch.as_tensor(idx[own.numpy()])]

        def sample(g: np.random.Generator, b: int):
            i = torch.as_tensor(g.integers(0, own.numel(), b))
            return Xc[own[i]], Mc[own[i]], Zs[i]

        rec = train_encoder(net, sample, steps=o.steps, batch=o.batch, lr=o.lr, seed=o.seed, progress=progress,
                            loss=latent_loss(weights))
        if o.residual:
            _start_residual_head(net, prior)
    # stage 2: the decoded pose
    t2 = time.perf_counter()
    pool = None
    if o.online:
        pool = np.concatenate([own_poses] + [m.subsample(o.tune_every).positions(include_end_sites=True)
                                             for m in motions])
    tune_loss = _stage_two(dm, enc, o, [n for n, _ in net.outputs], (Xc, Mc, Tc), pool, noise, rng, progress)
    rec.update({"seconds": time.perf_counter() - t0, "simulation_seconds": sim_seconds, "fit_seconds": fit_seconds,
                "tune_seconds": time.perf_counter() - t2, "tune_loss": tune_loss,
                "tune_rmse_mm": None if tune_loss is None or o.pose_metric != "squared" else 30.0 * math.sqrt(tune_loss),
                "tune_mpjpe_mm": None if tune_loss is None or o.pose_metric != "distance" else 30.0 * tune_loss,
                "samples": int(X.shape[0]), "poses": int(poses.shape[0]), "hidden": list(net.hidden),
                "draws": o.draws, "tune_steps": o.tune_steps, "heads": net.heads, "fit_targets": o.fit_targets,
                "stage1_samples": int(own.numel()), "online": o.online, "mirror": o.mirror,
                "tune_poses": int(Tc.shape[0] if pool is None else pool.shape[0]),
                "steps": 0 if start is not None else o.steps, "residual": o.residual,
                "residual_prior": o.residual_prior, "pose_metric": o.pose_metric, "clean_fraction": o.clean_fraction})
    net.extra["training"] = {k: rec[k] for k in ("seconds", "steps", "tune_steps", "samples", "poses", "heads",
                                                 "fit_targets", "online", "mirror", "tune_poses", "residual",
                                                 "residual_prior", "pose_metric", "clean_fraction")}
    if attach:
        rec["member"] = _attach_member(prior, net, add_member)
    return enc, rec


def _initial_net(prior: Any, names: list[str], template: torch.Tensor, o: EncoderTrainOptions, noise: NoiseModel,
                 start: DogEncoder | None) -> LatentEncoder:
    """A new network for :func:`train_dog_encoder` (template (P, 3): the mean pose), or a copy of ``start``'s
    after checking that it reads this model's points and predicts its latents."""
    P = template.shape[0]
    outputs = [(n, prior.nodes[n].latent_dim) for n in names] + ([("residual", prior.num_columns)] if o.residual
                                                                  else [])
    if start is None:
        return LatentEncoder(3 * P, outputs, o.hidden, kind=_KIND,
                             extra={"num_points": P, "template": np.round(template.numpy(), 6).tolist(),
                                    "noise": noise.to_dict(), "draws": o.draws}, heads=o.heads)
    if start.net.kind != _KIND or start.num_points != P or start.net.outputs != outputs:
        raise ValueError("start: the encoder does not fit this model (its points or latents differ, or one "
                         "predicts the feature residual and the other does not)")
    return copy.deepcopy(start.net)


@torch.no_grad()
def _start_residual_head(net: LatentEncoder, prior: Any) -> None:
    """Zero the residual outputs of ``net`` (every head) and scale them by each column's leaf noise std."""
    names = [n for n, _ in net.outputs]
    k = names.index("residual")
    a = sum(q for _, q in net.outputs[:k])
    D = net.outputs[k][1]
    nout = net.num_outputs
    sd = torch.empty(D, dtype=net.out_scale.dtype)
    for leaf in prior.spec.leaves:
        sd[prior.leaf_columns(leaf)] = float(prior.node(leaf).noise.detach().sqrt())
    net.out_mean[a:a + D] = 0.0
    net.out_scale[a:a + D] = sd
    last = net.net[-1]
    assert isinstance(last, torch.nn.Linear)
    for h in range(net.heads):
        last.weight[h * nout + a:h * nout + a + D] = 0.0
        last.bias[h * nout + a:h * nout + a + D] = 0.0


def _stage_two(dm: Any, enc: DogEncoder, o: EncoderTrainOptions, names: list[str],
               drawn: tuple[torch.Tensor, torch.Tensor, torch.Tensor], pool: np.ndarray | None,
               noise: NoiseModel, rng: np.random.Generator, progress: bool) -> float | None:
    """Stage 2 of :func:`train_dog_encoder` (the decoded pose): on the pre-drawn samples ``drawn`` (canonical
    values, mask, truth), or with ``pool`` (poses (N, P, 3), world) simulated afresh per batch
    (:func:`online_samples`). Returns the final smoothed loss (None without steps)."""
    if o.tune_steps <= 0:
        return None
    Xc, Mc, Tc = drawn
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    if pool is None:
        def tune_sample(g: np.random.Generator, b: int):
            i = torch.as_tensor(g.integers(0, Xc.shape[0], b))
            return Xc[i], Mc[i], Tc[i]
    else:
        sk = dm.skeleton
        pairs = mirror_pairs(sk.names, sk.end_site_parents) if o.mirror else None

        def tune_sample(g: np.random.Generator, b: int):
            return online_samples(dm, enc, pool[g.integers(0, pool.shape[0], b)], noise, g, pairs, o.clean_fraction)

    tune = train_encoder(enc.net, tune_sample, steps=o.tune_steps, batch=o.tune_batch, lr=o.tune_lr, seed=rng,
                         normalise=False, loss=pose_loss(dm, names, int(Tc.shape[1]), u.float(), o.residual_prior,
                                       o.pose_metric),
                         weight_decay=o.weight_decay, progress=progress, desc="decoded pose")
    return tune["loss"]


def _stage_one_targets(dm: Any, names: list[str], use: np.ndarray, poses: np.ndarray,
                       fit_targets: bool, residual: bool = False) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Stage 1's target latents (the model's frames ``use``, then with ``fit_targets`` the multi-start fit's
    latents of the extra ``poses[use.size:]``), their loss weights and the seconds the fits took. With
    ``residual`` the residual head's outputs get zero targets at zero weight (it starts in stage 2)."""
    Z = torch.cat([dm.prior.nodes[n].X.detach().float() for n in names], dim=1)[torch.as_tensor(use)]
    seconds = 0.0
    if fit_targets and poses.shape[0] > use.size:
        t1 = time.perf_counter()
        Z = torch.cat([Z, _fitted_latents(dm, poses[use.size:], names)])
        seconds = time.perf_counter() - t1
    weights = latent_loss_weights(dm.prior, names)
    if residual:
        D = dm.prior.num_columns
        Z = torch.cat([Z, Z.new_zeros(Z.shape[0], D)], 1)
        weights = torch.cat([weights, weights.new_zeros(D)])
    return Z, weights, seconds


def _fitted_latents(dm: Any, poses: np.ndarray, names: Sequence[str], chunk: int = 512) -> torch.Tensor:
    """Latents (N, sum q) of the multi-start fit (the fit's defaults) of clean poses (N, P, 3), every point
    visible: stage-1 targets for poses that are not the model's frames."""
    from .fitting import fit_to_joints

    out = []
    for s in range(0, poses.shape[0], chunk):
        res = fit_to_joints(dm, poses[s:s + chunk])
        out.append(torch.cat([torch.as_tensor(res.latents[n]).float() for n in names], dim=1))
    return torch.cat(out)


POSE_METRICS = ("squared", "distance")


def pose_loss(dm: Any, names: Sequence[str], num_points: int, uf: torch.Tensor, residual_prior: float = 0.0,
              metric: str = "squared") -> Any:
    """Stage 2's loss of :func:`train_dog_encoder` (a :func:`hgplvm.encoder.train_encoder` hook): every
    head's latents go through the GP means and forward kinematics (float32), each decoded pose is aligned
    to the true canonical joints (B, P, 3) in closed form (yaw about ``uf`` and translation) and the loss
    is the mean squared joint error in units of 30 mm, the smallest over the heads. ``names``: the network's
    output groups in order (the nodes, then ``"residual"`` when it predicts the feature residual).
    ``residual_prior`` > 0 adds that multiple of the fit's residual prior (``FitOptions``' defaults: ``e_d ~
    N(0, residual^2 noise_d)``, weighed against a data term of ``num_points`` points at ``sigma``, in this
    loss's units), so that the predicted pose is one the refinement's objective does not pull away from."""
    from .decoding import TreeDecoder
    from .fit_options import FitOptions
    from .fit_problem import Body

    fo = FitOptions()
    dec = TreeDecoder(dm.prior, "all", dtype=torch.float32, residual=fo.residual if "residual" in names else 0.0)
    body = Body(dm.layout, dm.skeleton, num_points, torch.float32)
    eye = torch.eye(3)
    pen = None
    if residual_prior > 0 and "residual" in names:
        # the fit's data term 0.5 sum_p |r_p|^2 / sigma^2 is P 0.03^2 / (2 sigma^2) times this loss, so its
        # residual prior 0.5 sum_d e_d^2 / var_d is sigma^2 / (P 0.03^2) sum_d e_d^2 / var_d in this loss's units
        sig = float(np.mean(np.asarray(fo.sigma, dtype=np.float64)))
        inv_var = dec.latent_scales()["residual"].float().pow(-2)
        pen = (residual_prior * sig**2 / (num_points * 0.03**2), inv_var)

    def loss(net: LatentEncoder, x: torch.Tensor, m: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        B, K = x.shape[0], net.heads
        flat = net.forward_heads(x, m).reshape(B * K, -1)
        z = dict(zip(names, torch.split(flat, [q for _, q in net.outputs], dim=1), strict=True))
        q = body.points(dec.features(z))
        a = truth.repeat_interleave(K, 0) if K > 1 else truth
        _, th, a0 = yaw_align_pairs(a, torch.ones(B * K, num_points), q, uf)
        Rr = yaw_rotation(th, uf, eye)
        res = (q - q.mean(1)[:, None]) @ Rr.transpose(-1, -2) + a0[:, None] - a
        d2 = sum3(res * res)
        # "squared": the mean squared joint error in units of (30 mm)^2; "distance": the mean joint distance
        # (the MPJPE) in units of 30 mm
        per = d2.mean(1) / 0.03**2 if metric == "squared" else (d2 + 1e-12).sqrt().mean(1) / 0.03
        if pen is not None:
            per = per + pen[0] * (z["residual"] ** 2 * pen[1]).sum(-1)
        return per.reshape(B, K).min(1).values.mean()

    return loss


# ---------------------------------------------------------------------------------------------- command line
def train_encoder_into(dm: Any, motions: Sequence[Any] = (), *, every: int = 10, progress: bool = False,
                       add_member: bool = False, members: int = DEFAULT_MEMBERS, alternate: bool = True,
                       **options: Any) -> dict[str, Any]:
    """Train the dog encoder of ``dm`` (attached, so that ``dm.save`` stores it) and note it in ``dm.info``:
    ``members`` networks of an ensemble, from seeds ``seed``, ``seed + 1``, ... (the first replaces any
    encoder of ``dm``; with ``add_member`` all are added to its existing ensemble, noted under
    ``info["encoder"]["members"]``). With ``alternate`` the members alternate stage 2's ``pose_metric``
    between ``"squared"`` and ``"distance"`` (starting from the one given): the mean and the median of the
    pose, whose average was measured better than seeds alone (:data:`DEFAULT_MEMBERS`). Returns the last
    network's record, with ``seconds`` summed over the members."""
    if int(members) < 1:
        raise ValueError(f"members must be >= 1, got {members}")
    seed = int(options.pop("seed", 0))
    metric = str(options.pop("pose_metric", "squared"))
    if metric not in POSE_METRICS:
        raise ValueError(f"pose_metric must be one of {POSE_METRICS}, got {metric!r}")
    total = 0.0
    rec: dict[str, Any] = {}
    for k in range(int(members)):
        add = add_member or k > 0
        mk = POSE_METRICS[(POSE_METRICS.index(metric) + k) % len(POSE_METRICS)] if alternate else metric
        _, rec = train_dog_encoder(dm, motions=motions, every=every, progress=progress, add_member=add,
                                   seed=seed + k, pose_metric=mk, **options)
        total += rec["seconds"]
        info = {key: rec[key] for key in ("seconds", "fit_seconds", "samples", "poses", "hidden", "draws", "steps",
                                          "tune_steps", "heads", "fit_targets", "online", "mirror", "tune_poses",
                                          "residual", "residual_prior", "pose_metric", "clean_fraction")}
        info["torch_threads"] = torch.get_num_threads()
        info["seed"] = seed + k
        if add:
            dm.info.setdefault("encoder", {}).setdefault("members", []).append(info)
        else:
            dm.info["encoder"] = info
    rec["seconds"] = total
    return rec
