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
   over the posterior's modes. It matters most for joints the frame does not see: on held-out training
   clips, 4 hypotheses cut the error of occluded legs by about 7 mm against the single best one.

The optimiser is a per-frame L-BFGS run on the whole batch (:func:`batched_lbfgs`): one batched objective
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
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from hgplvm.optim import batched_lbfgs
from skeleton import Motion, Skeleton, forward_kinematics

from ._files import savez_atomic
from .decoding import Decoder, PoolDecoder, make_decoder
from .weights import fitting_weights

__all__ = ["fit_to_joints", "FitResult", "FitOptions", "batched_lbfgs", "LOSSES"]

LOSSES = ("squared", "huber", "geman_mcclure")
_DTYPES = {"float64": torch.float64, "float32": torch.float32}


# ---------------------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit_to_joints`. Frozen; pass single fields as keywords to ``fit_to_joints``.

    Defaults were chosen on held-out *training* clips (4 of the 34 MANN training clips, never the test
    clips); see "estimators: fitting and evaluation" in bench/RESULTS.md.

    Model and objective
        ``free``: ``"all"`` every node's latent with the tree as prior / ``"root"`` the root latent only
        (flat GPLVM and PCA: their one latent) / ``"none"`` the best training pose (nearest neighbour).
        ``rotation``: ``"yaw"`` about ``up`` (camera-space up axis; a level camera) or ``"full"``.
        ``sigma``: the data term's noise scale (m; scalar or per camera axis). The default 0.015 m is
        below the simulated network's noise (20-40 mm): weighing the data four times more than a
        30 mm scale against the prior measured better on held-out training clips (equivalently: prior
        weight 0.25 at 30 mm); ``loss_scale`` 4 puts the robust threshold at 60 mm. ``loss``: ``"squared"``, ``"huber"`` or
        ``"geman_mcclure"`` with threshold ``loss_scale`` (in sigmas). ``prior_weight`` multiplies
        ``-log p(z)``. ``w2_rule`` / ``w2_scale``: see :mod:`estimators.weights`.
        ``prior_variance`` / ``variance_floor``: the tree prior's variances (:class:`~estimators.decoding.TreeDecoder`).
    Starts and hypotheses
        ``candidates`` training poses per frame survive the closed-form pre-alignment; the robustly
        re-aligned best ``starts`` are optimised; after ``prune_iter`` iterations the best ``hypotheses``
        continue. With ``hypotheses > 1`` the result is their combination (``combine``: ``"mean"``
        uniform; ``"softmin"`` weights ``exp(-(f - f_min) / temperature)``; ``"parts"`` softmin for
        visible parts, uniform for unseen ones).
    Optimiser
        ``coarse_iter``: root-only iterations before the all-latent stage (0: start the all-latent stage
        from the training latents of every node); ``fine_iter``: iterations of the main stage;
        ``history``, ``tol``: L-BFGS memory and stopping; ``scale_latents``: optimise latents in units
        of their lengthscales. ``dtype``: poses and FK; ``gp_dtype``: the GP products (float32 measured as
        accurate as float64, and faster).
    Frames and sequences
        ``min_visible``: fewer visible points of positive weight flag the frame. ``sequence``: frames are
        consecutive (neighbour starts); ``smoothness``, ``smooth_iter``: the temporal term and its L-BFGS
        iterations. ``estimate_shape``, ``shape_rounds``: fit the bone lengths with the shape model.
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
    temperature: float = 1.0
    coarse_iter: int = 0
    fine_iter: int = 10
    history: int = 8
    tol: float = 1e-6
    scale_latents: bool = True
    prior_variance: str = "reference"
    variance_floor: float = 0.0
    residual: float = 4.0
    min_visible: int = 6
    sequence: bool = False
    smoothness: float = 0.0
    smooth_iter: int = 50
    estimate_shape: bool = False
    shape_rounds: int = 2
    dtype: str = "float64"
    gp_dtype: str = "float32"
    chunk: int = 4096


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
    fps : float
        Frames per second of the fit.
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
    def fps(self) -> float:
        return self.num_frames / self.seconds if self.seconds > 0 else math.inf

    def to_motion(self, fps: float = 30.0, name: str = "fit") -> Motion:
        """The fitted motion (camera space) as a :class:`skeleton.Motion`."""
        return Motion(self.skeleton, self.local_rotations, self.root_translation, None, fps=fps, name=name)

    def write_bvh(self, path: Any, fps: float = 30.0, unit: str = "cm") -> None:
        """Write the fitted motion as BVH (camera space; open it in Blender or any BVH viewer)."""
        from skeleton import write_bvh

        write_bvh(path, self.to_motion(fps), unit=unit)

    def save_npz(self, path: Any) -> None:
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
        savez_atomic(path, **arrays)


# ---------------------------------------------------------------------------------------------- small sums
def _sum3(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1)`` for a last dimension of 3, as a matrix-vector product (torch's reduction over a last
    dimension of 3 is an order of magnitude slower on CPU; measured in bench/bench_fitting.py's notes)."""
    return x @ x.new_ones(3)


def _cross_axis(u: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``u x q`` for one axis ``u`` (3,) and vectors ``q`` (..., 3), elementwise (cheaper than linalg.cross)."""
    u0, u1, u2 = (float(v) for v in u)
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    return torch.stack([u1 * z - u2 * y, u2 * x - u0 * z, u0 * y - u1 * x], dim=-1)


# ---------------------------------------------------------------------------------------------- rotations
def _hat(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack([z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z],
                       -1).reshape(w.shape[:-1] + (3, 3))


def _rotvec(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)``; smooth at 0."""
    t2 = _sum3(w * w)
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / t2s)
    K = _hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _align_up(up: torch.Tensor) -> torch.Tensor:
    """The smallest rotation taking the model's up (+y) to ``up`` (3,)."""
    y = torch.tensor([0.0, 1.0, 0.0], dtype=up.dtype)
    v = torch.linalg.cross(y, up)
    c = float((y * up).sum())
    if float(v.norm()) < 1e-12:
        return torch.eye(3, dtype=up.dtype) if c > 0 else torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=up.dtype))
    ang = math.atan2(float(v.norm()), c)
    return _rotvec(v / v.norm() * ang)


# ---------------------------------------------------------------------------------------------- loss
def _rho(s: torch.Tensor, loss: str, c: float) -> torch.Tensor:
    """Robust loss of squared scaled residual norms ``s``."""
    if loss == "squared":
        return 0.5 * s
    if loss == "huber":
        r = (s + 1e-12).sqrt()
        return torch.where(r <= c, 0.5 * s, c * (r - 0.5 * c))
    if loss == "geman_mcclure":
        return 0.5 * s * c * c / (s + c * c)
    raise ValueError(f"unknown loss {loss!r}; choose from {LOSSES}")


def _rho_weight(s: torch.Tensor, loss: str, c: float) -> torch.Tensor:
    """IRLS weight ``rho'(s) / (1/2)`` of squared residuals (1 for the squared loss)."""
    if loss == "squared":
        return torch.ones_like(s)
    if loss == "huber":
        return torch.clamp(c / (s + 1e-12).sqrt(), max=1.0)
    return (c * c / (s + c * c)) ** 2


# ---------------------------------------------------------------------------------------------- optimiser
# ---------------------------------------------------------------------------------------------- body
class _Body:
    """Features -> points in the model frame (``P`` = joints or joints + end sites)."""

    def __init__(self, layout: Any, sk: Skeleton, num_points: int, dtype: torch.dtype) -> None:
        self.layout, self.sk, self.dtype = layout, sk, dtype
        self.sites = num_points > sk.num_joints
        self.offsets = torch.tensor(np.array(sk.offsets), dtype=dtype)
        self.site_offsets = torch.tensor(np.array(sk.end_site_offsets), dtype=dtype)

    def set_skeleton(self, sk: Skeleton) -> None:
        self.sk = sk
        self.offsets = torch.tensor(np.array(sk.offsets), dtype=self.dtype)
        self.site_offsets = torch.tensor(np.array(sk.end_site_offsets), dtype=self.dtype)

    def pose(self, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        R, root = self.layout.from_features(Y)
        return R, root

    def points(self, Y: torch.Tensor, offsets: torch.Tensor | None = None,
               site_offsets: torch.Tensor | None = None) -> torch.Tensor:
        R, root = self.pose(Y)
        return forward_kinematics(
            self.sk, R, root, offsets=self.offsets if offsets is None else offsets,
            include_end_sites=self.sites,
            end_site_offsets=(self.site_offsets if site_offsets is None else site_offsets) if self.sites else None,
        )


# ---------------------------------------------------------------------------------------------- starts
def _yaw_pool(Q: torch.Tensor, u: torch.Tensor) -> dict[str, torch.Tensor]:
    """Pool-side matrices of :func:`_yaw_align` (computed once per pool): Q (N, P, 3), up axis u (3,)."""
    N, P, _ = Q.shape
    Qpar = (Q @ u)[..., None] * u
    Qx = _cross_axis(u, Q)
    return {
        "perpT": (Q - Qpar).reshape(N, -1).T.contiguous(),  # (3P, N)
        "crossT": Qx.reshape(N, -1).T.contiguous(),
        "parT": Qpar.reshape(N, -1).T.contiguous(),
        "sq": _sum3(Q * Q).T.contiguous(),  # (P, N)
        "coords": Q.permute(2, 1, 0).contiguous(),  # (3, P, N)
    }


def _yaw_align(a: torch.Tensor, w: torch.Tensor, Q: torch.Tensor, u: torch.Tensor,
               pool: dict[str, torch.Tensor] | None = None, angles: bool = True):
    """Closed-form weighted alignment about the up axis ``u`` of every pool pose to every frame.

    a (B, P, 3) frames (0 where missing), w (B, P), Q (N, P, 3) pool poses (up = u); ``pool`` from
    :func:`_yaw_pool`. Returns the weighted squared residual (B, N), the angles (B, N), and the centroids
    a0 (B, 3).
    """
    pool = _yaw_pool(Q, u) if pool is None else pool
    B = a.shape[0]
    W = w.sum(-1).clamp_min(1e-12)  # (B,)
    a0 = (w.unsqueeze(-2) @ a).squeeze(-2) / W[:, None]
    ac = (a - a0[:, None]) * (w[..., None] > 0)
    wa = (w[..., None] * ac).reshape(B, -1)  # (B, 3P)
    C = wa @ pool["perpT"]
    Sv = wa @ pool["crossT"]
    Pv = wa @ pool["parT"]
    theta = torch.atan2(Sv, C) if angles else None
    value = Pv + torch.sqrt(C * C + Sv * Sv)
    wq = [w @ pool["coords"][k] for k in range(3)]  # W * q0, 3 x (B, N)
    wq2 = w @ pool["sq"]  # (B, N)
    Ea = (w * _sum3(ac * ac)).sum(-1)  # (B,)
    E = Ea[:, None] + wq2 - (wq[0] * wq[0] + wq[1] * wq[1] + wq[2] * wq[2]) / W[:, None] - 2 * value
    return E.clamp_min(0.0), theta, a0


def _kabsch(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor):
    """Weighted Kabsch: rotation (M, 3, 3) and translation (M, 3) with R q + t ~ a; a, q (M, P, 3), w (M, P)."""
    W = w.sum(-1).clamp_min(1e-12)
    a0 = (w[..., None] * a).sum(1) / W[:, None]
    q0 = (w[..., None] * q).sum(1) / W[:, None]
    H = torch.einsum("mp,mpi,mpj->mij", w, q - q0[:, None], a - a0[:, None])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    t = a0 - (R @ q0[..., None])[..., 0]
    return R, t


def _yaw_rotation(theta: torch.Tensor, u: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
    return _rotvec(theta[..., None] * u) @ U


# ---------------------------------------------------------------------------------------------- fitting
def _check_input(joints: Any, confidence: Any, sk: Skeleton) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        X = np.array(joints, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"joints must be a numeric array (T, P, 3): {e}") from None
    if X.ndim == 2 and X.shape[-1] == 3:
        X = X[None]
    J, E = sk.num_joints, sk.num_end_sites
    allowed = f"{J} (joints)" + (f" or {J + E} (joints then end sites)" if E else "")
    if X.ndim != 3 or X.shape[-1] != 3:
        raise ValueError(f"joints must have shape (T, P, 3) with P = {allowed}, got {X.shape}")
    if X.shape[1] not in (J, J + E):
        raise ValueError(f"joints have {X.shape[1]} points per frame but the model's skeleton has {allowed}")
    if X.shape[0] == 0:
        raise ValueError("joints have no frames")
    if np.isinf(X).any():
        t, j = np.argwhere(np.isinf(X).any(-1))[0]
        raise ValueError(f"joint {j} of frame {t} has an infinite coordinate (use NaN for a missing joint)")
    nan = np.isnan(X)
    part = nan.any(-1) & ~nan.all(-1)
    if part.any():
        t, j = np.argwhere(part)[0]
        raise ValueError(f"joint {j} of frame {t} has some NaN coordinates but not all "
                         "(a missing joint must be NaN in x, y and z)")
    C = None
    if confidence is not None:
        try:
            C = np.array(confidence, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"confidence must be a numeric array (T, P): {e}") from None
        if C.ndim == 1 and X.shape[0] == 1:
            C = C[None]
        if C.shape != X.shape[:2]:
            raise ValueError(f"confidence must have shape {X.shape[:2]} (frames, points), got {C.shape}")
        if not np.isfinite(C).all():
            t, j = np.argwhere(~np.isfinite(C))[0]
            raise ValueError(f"confidence of joint {j} in frame {t} is not finite")
        if (C < 0).any():
            t, j = np.argwhere(C < 0)[0]
            raise ValueError(f"confidence of joint {j} in frame {t} is negative ({C[t, j]})")
    return X, C


def _check_skeleton(model_sk: Skeleton, sk: Skeleton | None) -> Skeleton:
    if sk is None:
        return model_sk
    if not isinstance(sk, Skeleton):
        raise ValueError(f"skeleton must be a skeleton.Skeleton, got {type(sk).__name__}")
    if sk.names != model_sk.names or not np.array_equal(sk.parents, model_sk.parents) or \
            not np.array_equal(sk.end_site_parents, model_sk.end_site_parents):
        raise ValueError(
            f"the skeleton ({sk.num_joints} joints, {list(sk.names)[:4]}...) is not the one the model was "
            f"trained on ({model_sk.num_joints} joints, {list(model_sk.names)[:4]}...)"
        )
    return sk


class _Problem:
    """Packing of one stage's variables and its batched objective."""

    def __init__(self, fitter: _Fitter, decoder: Decoder, rows_data: torch.Tensor,
                 R0: torch.Tensor, free_rot: str) -> None:
        self.f, self.decoder, self.data_rows = fitter, decoder, rows_data
        self.R0 = R0  # (M, 3, 3) reference rotation of each row
        self.nrot = 1 if free_rot == "yaw" else 3
        self.dims = dict(decoder.dims)
        self.nlat = sum(self.dims.values())
        self.n = self.nlat + self.nrot + 3
        # optimiser units: a latent dimension in units of its lengthscale (equal curvature), the rotation in
        # r_scale radians, the translation in units of sigma
        scales = decoder.latent_scales() if fitter.opt.scale_latents else {}
        self.zs = {k: scales.get(k, torch.ones(q, dtype=fitter.dtype)).to(fitter.dtype) for k, q in self.dims.items()}

    def pack(self, z: Mapping[str, torch.Tensor], t: torch.Tensor) -> torch.Tensor:
        M = t.shape[0]
        parts = [z[k].reshape(M, -1) / self.zs[k] for k in self.dims]
        rot = torch.zeros(M, self.nrot, dtype=t.dtype)
        return torch.cat(parts + [rot, t / self.f.t_scale], dim=1)

    def unpack(self, x: torch.Tensor, rows: torch.Tensor):
        z, start = {}, 0
        for k, q in self.dims.items():
            z[k] = x[:, start:start + q] * self.zs[k]
            start += q
        w = x[:, start:start + self.nrot] * self.f.r_scale
        start += self.nrot
        t = x[:, start:start + 3] * self.f.t_scale
        dR = _rotvec(w * self.f.u if self.nrot == 1 else w)
        R = dR @ self.R0[rows]
        return z, R, t

    def __call__(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        z, R, t = self.unpack(x, rows)
        dec = self.decoder.subset(rows)
        Y = dec.features(z)
        pts = self.f.body.points(Y)
        cam = pts @ R.transpose(-1, -2) + t[:, None, :]
        d = self.data_rows[rows]
        res = (cam - self.f.y[d]) / self.f.sigma
        s = _sum3(res * res)
        data = (self.f.w[d] * _rho(s, self.f.opt.loss, self.f.opt.loss_scale)).sum(-1)
        prior = dec.neg_log_prior(z) if self.nlat else torch.zeros_like(data)
        return data + self.f.opt.prior_weight * prior


class _Fitter:
    def __init__(self, dog_model: Any, X: np.ndarray, W: np.ndarray, sk: Skeleton, opt: FitOptions) -> None:
        self.dm, self.opt = dog_model, opt
        self.dtype = torch.float64 if opt.dtype == "float64" else torch.float32
        self.body = _Body(dog_model.layout, sk, X.shape[1], self.dtype)
        self.y = torch.as_tensor(np.nan_to_num(X, nan=0.0), dtype=self.dtype)
        self.w = torch.as_tensor(W, dtype=self.dtype)
        sig = np.broadcast_to(np.asarray(opt.sigma, dtype=np.float64), (3,))
        if not (np.all(np.isfinite(sig)) and np.all(sig > 0)):
            raise ValueError(f"sigma must be positive, got {opt.sigma}")
        self.sigma = torch.as_tensor(sig.copy(), dtype=self.dtype)
        u = torch.as_tensor(np.asarray(opt.up, dtype=np.float64))
        if u.shape != (3,) or not float(u.norm()) > 0:
            raise ValueError(f"up must be a non-zero 3-vector, got {opt.up}")
        self.u = (u / u.norm()).to(self.dtype)
        self.U = _align_up(self.u.double()).to(self.dtype)
        self.t_scale = float(sig.mean())
        self.r_scale = 0.1
        self.timings: dict[str, float] = {}

    # -------------------------------------------------------------- pool
    def pool_points(self, decoder: Decoder) -> torch.Tensor:
        """Pool poses' points in the model frame rotated so that up is ``u``: (N, P, 3)."""
        cache = self.dm.__dict__.setdefault("_fit_cache", {})
        key = (type(decoder).__name__, getattr(decoder, "free", None), self.body.sites, self.dtype,
               self.body.offsets.numpy().tobytes(), id(self.dm.prior),
               tuple(int(p._version) for p in getattr(self.dm.prior, "parameters", lambda: [])()))
        if key not in cache:
            F = decoder.pool_features().to(self.dtype)
            with torch.no_grad():
                cache[key] = torch.cat([self.body.points(F[i:i + self.opt.chunk])
                                        for i in range(0, F.shape[0], self.opt.chunk)])
        return cache[key] @ self.U.T

    def select_starts(self, decoder: Decoder, frames: torch.Tensor, extra: torch.Tensor | None):
        """Start candidates of ``frames``: pool index (B, S), rotation (B, S, 3, 3), translation (B, S, 3)."""
        opt = self.opt
        Q = self.pool_points(decoder)
        N = Q.shape[0]
        a, w = self.y[frames], self.w[frames]
        K = min(opt.candidates, N)
        with torch.no_grad():
            if opt.rotation == "yaw":
                key = ("yaw_pool", id(Q))
                if getattr(self, "_yaw_key", None) != key:
                    self._yaw_key, self._yaw_cache = key, _yaw_pool(Q, self.u)
                E, _, _ = _yaw_align(a, w, Q, self.u, self._yaw_cache, angles=False)
                idx = torch.topk(E, K, dim=1, largest=False).indices  # (B, K)
            else:
                idx = self._distance_prescreen(a, w, Q, K)
            if extra is not None:
                idx = torch.cat([idx, extra], dim=1)
            Bn, Kc = idx.shape
            q = Q[idx.reshape(-1)].reshape(Bn, Kc, -1, 3)
            ar = a[:, None].expand(-1, Kc, -1, -1)
            wr = w[:, None].expand(-1, Kc, -1)
            # robust re-alignment: Kabsch (full) or yaw (level) with IRLS weights, twice
            ww = wr.clone()
            for _ in range(3):
                if opt.rotation == "yaw":
                    E2, th2, _ = _yaw_align_pairs(ar, ww, q, self.u)
                    Rr = _yaw_rotation(th2, self.u, torch.eye(3, dtype=self.dtype))
                    W = ww.sum(-1).clamp_min(1e-12)
                    a0 = (ww.unsqueeze(-2) @ ar).squeeze(-2) / W[..., None]
                    q0 = (ww.unsqueeze(-2) @ q).squeeze(-2) / W[..., None]
                    t = a0 - (Rr @ q0[..., None])[..., 0]
                else:
                    Rr, t = _kabsch(ar.reshape(Bn * Kc, -1, 3), ww.reshape(Bn * Kc, -1), q.reshape(Bn * Kc, -1, 3))
                    Rr, t = Rr.reshape(Bn, Kc, 3, 3), t.reshape(Bn, Kc, 3)
                res = (q @ Rr.transpose(-1, -2) + t[..., None, :] - ar) / self.sigma
                s = _sum3(res * res)
                ww = wr * _rho_weight(s, opt.loss, opt.loss_scale)
            score = (wr * _rho(s, opt.loss, opt.loss_scale)).sum(-1)  # (B, Kc)
            S = min(opt.starts, Kc)
            best = torch.topk(score, S, dim=1, largest=False).indices
            pick = torch.gather(idx, 1, best)
            Rb = torch.gather(Rr, 1, best[..., None, None].expand(-1, -1, 3, 3)) @ self.U
            tb = torch.gather(t, 1, best[..., None].expand(-1, -1, 3))
        return pick, Rb, tb

    def unseen_joints(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, J) joints whose body part has no point of positive weight in the frame."""
        cache = getattr(self, "_part_index", None)
        if cache is None:
            layout, sk = self.body.layout, self.body.sk
            owner = {n: p for p, js in layout.parts.items() for n in js}
            names = list(dict.fromkeys(owner.values()))
            jp = torch.tensor([names.index(owner[n]) if n in owner else -1 for n in sk.names])
            P = self.w.shape[1]
            pp = torch.cat([jp, jp[torch.as_tensor(sk.end_site_parents, dtype=torch.int64)]])[:P]
            onehot = torch.stack([(pp == k) for k in range(len(names))], 1).to(self.w.dtype)  # (P, parts)
            cache = self._part_index = (jp, onehot)
        jp, onehot = cache
        seen = (self.w[frames] > 0).to(self.w.dtype) @ onehot > 0  # (B, parts)
        out = torch.zeros(frames.numel(), jp.numel(), dtype=torch.bool)
        known = jp >= 0
        out[:, known] = ~seen[:, jp[known]]
        return out

    def _distance_prescreen(self, a, w, Q, K):
        """Rotation-invariant pre-screen: weighted squared differences of pairwise joint distances."""
        P = a.shape[1]
        iu = torch.triu_indices(P, P, 1)
        da = (a[:, iu[0]] - a[:, iu[1]]).norm(dim=-1)  # (B, pairs)
        wa = w[:, iu[0]] * w[:, iu[1]]
        dq = (Q[:, iu[0]] - Q[:, iu[1]]).norm(dim=-1)  # (N, pairs)
        E = (wa * da * da).sum(-1, keepdim=True) - 2 * (wa * da) @ dq.T + wa @ (dq * dq).T
        return torch.topk(E, min(K, Q.shape[0]), dim=1, largest=False).indices

    # -------------------------------------------------------------- stages
    def run_stage(self, decoder: Decoder, z0: Mapping[str, torch.Tensor], R0: torch.Tensor, t0: torch.Tensor,
                  data_rows: torch.Tensor, iters: int, desc: str, progress: bool,
                  pool_index: torch.Tensor | None = None):
        decoder.set_reference(z0, pool_index)
        prob = _Problem(self, decoder, data_rows, R0, self.opt.rotation)
        x0 = prob.pack(z0, t0)
        rows = torch.arange(x0.shape[0])
        x, f, stats = batched_lbfgs(prob, x0, max_iter=iters, history=self.opt.history, tol=self.opt.tol,
                                    progress=progress, desc=desc)
        with torch.no_grad():
            z, R, t = prob.unpack(x, rows)
        return {k: v.detach() for k, v in z.items()}, R.detach(), t.detach(), f, stats


def fit_to_joints(
    model: Any,
    joints: Any,
    confidence: Any = None,
    *,
    skeleton: Skeleton | None = None,
    init: FitResult | None = None,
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
    from dataclasses import replace

    from .dog import DogModel

    t_start = time.perf_counter()
    if not isinstance(model, DogModel):
        model = DogModel.load(model)
    opt = options or FitOptions()
    if overrides:
        unknown = set(overrides) - set(FitOptions.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown fit options {sorted(unknown)}; see FitOptions")
        opt = replace(opt, **overrides)
    _check_options(opt)
    sk = _check_skeleton(model.skeleton, skeleton)
    X, C = _check_input(joints, confidence, sk)
    T, P = X.shape[:2]
    W = fitting_weights(X, sk, C, rule=opt.w2_rule, scale=opt.w2_scale)
    visible = (W > 0).sum(-1)
    flagged = visible < opt.min_visible
    if flagged.all():
        raise ValueError(
            f"no frame has at least {opt.min_visible} visible joints with positive weight "
            f"(most: {int(visible.max())}); nothing to fit"
        )
    shape_model = None
    coeffs = None
    if opt.estimate_shape:
        from skeleton.shape import ShapeModel

        shape_model = ShapeModel.default_dog(sk) if not hasattr(model, "shape_model") else model.shape_model
        coeffs = _initial_shape(shape_model, X[~flagged], W[~flagged], sk)
        sk = shape_model.apply(sk, coeffs)
        W = fitting_weights(X, sk, C, rule=opt.w2_rule, scale=opt.w2_scale)
    fitter = _Fitter(model, X, W, sk, opt)
    frames = torch.as_tensor(np.flatnonzero(~flagged))
    timings: dict[str, float] = {}

    if model.kind == "poses" and opt.free != "none":
        raise ValueError("a pose library has no latent space: fit it with free='none' (nearest neighbour)")
    stages = _stages(model, opt)
    decoder = stages[-1][1]
    z, R, t, f, pick = _fit_frames(fitter, stages, frames, opt, init, progress, timings)
    if opt.estimate_shape and shape_model is not None:
        for _ in range(opt.shape_rounds):
            coeffs = _refine_shape(fitter, shape_model, model, decoder, frames, z, R, t, pick, coeffs, sk_base=_check_skeleton(model.skeleton, skeleton))
            sk = shape_model.apply(_check_skeleton(model.skeleton, skeleton), coeffs)
            fitter.body.set_skeleton(sk)
            z, R, t, f, pick = _fit_frames(fitter, stages, frames, opt, init, progress, timings)
    if opt.smoothness > 0 and opt.sequence and frames.numel() > 1:
        fitter._combined = None  # the smoothed sequence is the best hypotheses' (see FitOptions)
        t1 = time.perf_counter()
        z, R, t, f = _smooth(fitter, decoder, frames, z, R, t, pick, opt, progress)
        timings["smooth"] = time.perf_counter() - t1
    return _result(fitter, model, decoder, X, W, flagged, frames, z, R, t, f, pick, sk, coeffs,
                   time.perf_counter() - t_start, timings)


def _check_options(opt: FitOptions) -> None:
    if opt.free not in ("all", "root", "none"):
        raise ValueError(f"free must be 'all', 'root' or 'none', got {opt.free!r}")
    if opt.rotation not in ("yaw", "full"):
        raise ValueError(f"rotation must be 'yaw' or 'full', got {opt.rotation!r}")
    if opt.loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {opt.loss!r}")
    if not opt.loss_scale > 0:
        raise ValueError(f"loss_scale must be positive, got {opt.loss_scale}")
    if opt.starts < 1 or opt.candidates < 1:
        raise ValueError(f"starts and candidates must be >= 1, got {opt.starts}, {opt.candidates}")
    if opt.prior_weight < 0 or opt.smoothness < 0:
        raise ValueError("prior_weight and smoothness must be >= 0")
    for name in ("dtype", "gp_dtype"):
        if getattr(opt, name) not in _DTYPES:
            raise ValueError(f"{name} must be 'float64' or 'float32', got {getattr(opt, name)!r}")
    if opt.combine not in ("mean", "softmin", "parts"):
        raise ValueError(f"combine must be 'mean', 'softmin' or 'parts', got {opt.combine!r}")
    if not opt.temperature > 0:
        raise ValueError(f"temperature must be positive, got {opt.temperature}")
    if opt.min_visible < 1:
        raise ValueError(f"min_visible must be >= 1, got {opt.min_visible}")


def _stages(model: Any, opt: FitOptions) -> list[tuple[str, Decoder, int]]:
    """The optimisation stages: (name, decoder, iterations).

    ``free="all"`` with a tree: an optional root-only stage of ``coarse_iter`` iterations, then the
    all-latent stage of ``fine_iter``. Otherwise (root latent, flat GPLVM, PCA coefficients, or the rigid
    transform alone) one stage of ``coarse_iter + fine_iter`` iterations.
    """
    dt = _DTYPES[opt.gp_dtype]
    if opt.free == "none":
        return [("rigid", make_decoder(model.prior, "none"), opt.coarse_iter + opt.fine_iter)]
    fine = opt.free == "all" and model.kind == "hgplvm" and opt.fine_iter > 0
    root = make_decoder(model.prior, "root", prior_variance=opt.prior_variance, dtype=dt)
    if not fine:
        return [("coarse", root, opt.coarse_iter + opt.fine_iter)]
    stages: list[tuple[str, Decoder, int]] = []
    if opt.coarse_iter > 0:
        stages.append(("coarse", root, opt.coarse_iter))
    stages.append(("fine", make_decoder(model.prior, "all", prior_variance=opt.prior_variance, dtype=dt,
                                        variance_floor=opt.variance_floor, residual=opt.residual),
                   opt.fine_iter))
    return stages


def _keep(ok: torch.Tensor, new: tuple, old: tuple) -> tuple:
    """Rows where ``ok`` from ``new`` = (z, R, t, f), others from ``old``."""
    z = {k: torch.where(ok[:, None], new[0][k], old[0][k]) for k in new[0]}
    return (z, torch.where(ok[:, None, None], new[1], old[1]), torch.where(ok[:, None], new[2], old[2]),
            torch.where(ok, new[3], old[3]))


def _fit_frames(fitter: _Fitter, stages: list[tuple[str, Decoder, int]], frames: torch.Tensor, opt: FitOptions,
                init: FitResult | None, progress: bool, timings: dict[str, float]):
    """Starts, then the stages; the first stage runs ``prune_iter`` iterations from every start before the
    best start per frame is kept. Returns (z, R, t, f, start index) per fitted frame."""
    B = frames.numel()
    t0 = time.perf_counter()
    first = stages[0][1]
    extra = None
    if init is not None:
        extra = torch.as_tensor(np.full((B, 1), int(init.start_index[-1])), dtype=torch.int64)
    pick, R, t = fitter.select_starts(first, frames, extra)
    if opt.sequence and B > 1:
        # also start from the neighbours' best starts
        nb = torch.cat([pick[:1, :1], pick[:-1, :1]]), torch.cat([pick[1:, :1], pick[-1:, :1]])
        nR = torch.cat([R[:1, :1], R[:-1, :1]]), torch.cat([R[1:, :1], R[-1:, :1]])
        nt = torch.cat([t[:1, :1], t[:-1, :1]]), torch.cat([t[1:, :1], t[-1:, :1]])
        pick = torch.cat([pick, *nb], 1)
        R = torch.cat([R, *nR], 1)
        t = torch.cat([t, *nt], 1)
    S = pick.shape[1]
    timings["starts"] = timings.get("starts", 0.0) + time.perf_counter() - t0
    flat_pick = pick.reshape(-1)
    z = {k: v.to(fitter.dtype) for k, v in first.pool_latents(flat_pick).items()}
    H = 1 if opt.free == "none" else max(1, min(opt.hypotheses, S))  # nearest neighbour: the one best pose
    rows = frames.repeat_interleave(H)
    state: tuple | None = None
    pick1 = flat_pick
    prev: Decoder | None = None
    for si, (name, dec, iters) in enumerate(stages):
        t1 = time.perf_counter()
        evals = 0
        if si == 0:
            if isinstance(dec, PoolDecoder):
                dec.set_rows(flat_pick)
            it1 = min(opt.prune_iter, iters) if S > H else iters
            zs, Rs, ts, fs, st = fitter.run_stage(dec, z, R.reshape(-1, 3, 3), t.reshape(-1, 3),
                                                  frames.repeat_interleave(S), it1, name, progress, flat_pick)
            evals += st["evaluations"]
            fs = torch.where(torch.isfinite(fs), fs, torch.full_like(fs, math.inf)).reshape(B, S)
            keep = torch.topk(fs, H, dim=1, largest=False).indices  # (B, H)
            sel = (torch.arange(B)[:, None] * S + keep).reshape(-1)
            state = ({k: v[sel] for k, v in zs.items()}, Rs[sel], ts[sel], fs.reshape(-1)[sel])
            pick1 = flat_pick[sel]
            if isinstance(dec, PoolDecoder):
                dec.set_rows(pick1)
            iters -= it1
            if iters > 0:
                zs, Rs, ts, fs, st = fitter.run_stage(dec, state[0], state[1], state[2], rows, iters, name, progress)
                evals += st["evaluations"]
                state = _keep(torch.isfinite(fs) & (fs <= state[3]), (zs, Rs, ts, fs), state)
        else:
            assert state is not None and prev is not None
            zin = prev.all_latents(state[0]) if hasattr(prev, "all_latents") else state[0]
            zs, Rs, ts, fs, st = fitter.run_stage(dec, zin, state[1], state[2], rows, iters, name, progress)
            evals += st["evaluations"]
            # the objectives of two stages differ (priors): keep the new stage wherever it is finite
            state = _keep(torch.isfinite(fs), (zs, Rs, ts, fs), (zin, state[1], state[2], state[3]))
        prev = dec
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t1
        timings[f"{name}_row_evals"] = timings.get(f"{name}_row_evals", 0.0) + evals / max(1, B)
    assert state is not None
    fitter._final = stages[-1][1]
    zs, Rs, ts, fs = state
    fs = torch.where(torch.isfinite(fs), fs, torch.full_like(fs, math.inf)).reshape(B, H)
    best = fs.argmin(1)
    sel = torch.arange(B) * H + best
    fitter._combined = _combine(fitter, fitter._final, state, pick1, B, H, opt, frames) if H > 1 else None
    return {k: v[sel] for k, v in zs.items()}, Rs[sel], ts[sel], fs.gather(1, best[:, None])[:, 0], pick1[sel]


def _combine(fitter: _Fitter, dec: Decoder, state: tuple, pick: torch.Tensor, B: int, H: int, opt: FitOptions,
             frames: torch.Tensor):
    """The posterior-mean pose of each frame's ``H`` fitted hypotheses: weighted chordal means of every local
    rotation (the root's in camera space) and the mean root position. Returns (local rotations (B, J, 3, 3)
    with the root in camera space, root position (B, 3)).

    Weights per hypothesis: ``"mean"`` uniform; ``"softmin"`` ``exp(-(f - f_min) / temperature)``;
    ``"parts"`` softmin for the joints of parts with a visible point and uniform for the joints of parts
    the frame does not see at all (their posterior is broad: the mean of the hypotheses is the better
    estimate, while the visible parts are pinned by the data)."""
    z, R, t, f = state
    with torch.no_grad():
        if isinstance(dec, PoolDecoder):
            dec.set_rows(pick)
        Rl, root = fitter.body.pose(dec.features(z))
        Rl = torch.cat([(R @ Rl[:, 0])[:, None], Rl[:, 1:]], dim=1)
        rc = (R @ root[..., None])[..., 0] + t
        f = torch.where(torch.isfinite(f), f, torch.full_like(f, math.inf)).reshape(B, H)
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
        Rm = U @ Vh
        pm = (w[..., None] * rc.reshape(B, H, 3)).sum(1)
    return Rm, pm


def _final_decoder(fitter: _Fitter, decoder: Decoder | None = None) -> Decoder:
    return fitter._final  # type: ignore[attr-defined]


def _smooth(fitter: _Fitter, decoder: Decoder, frames, z, R, t, pick, opt: FitOptions, progress: bool):
    """Joint refinement of the whole sequence with a velocity penalty on the joints."""
    dec = _final_decoder(fitter, decoder)
    dec.set_reference(z)
    prob = _Problem(fitter, dec, frames, R, opt.rotation)
    x = prob.pack(z, t).requires_grad_(True)
    rows = torch.arange(x.shape[0])
    lam = opt.smoothness
    optim = torch.optim.LBFGS([x], lr=1.0, max_iter=opt.smooth_iter, max_eval=opt.smooth_iter * 2,
                              history_size=20, line_search_fn="strong_wolfe",
                              tolerance_grad=1e-9, tolerance_change=1e-12)
    consecutive = (frames[1:] - frames[:-1]) == 1

    def closure():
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
    return {k: v.detach() for k, v in zz.items()}, RR, tt, f


def _initial_shape(shape_model: Any, X: np.ndarray, W: np.ndarray, sk: Skeleton) -> np.ndarray:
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


def _refine_shape(fitter: _Fitter, shape_model: Any, model: Any, decoder: Decoder, frames, z, R, t, pick,
                  coeffs: np.ndarray, sk_base: Skeleton) -> np.ndarray:
    """Shape coefficients shared by all frames, poses and transforms held fixed (L-BFGS)."""
    dec = _final_decoder(fitter, decoder)
    with torch.no_grad():
        Y = dec.features(z)
        Rl, root = fitter.body.pose(Y)
    c = torch.as_tensor(coeffs, dtype=fitter.dtype).clone().requires_grad_(True)
    opt = fitter.opt
    sites = fitter.body.sites
    optim = torch.optim.LBFGS([c], lr=1.0, max_iter=30, max_eval=60, line_search_fn="strong_wolfe")
    y, w = fitter.y[frames], fitter.w[frames]

    def closure():
        optim.zero_grad()
        off = shape_model.offsets(c, sk_base, include_end_sites=sites)
        J = sk_base.num_joints
        pts = forward_kinematics(sk_base, Rl, root, offsets=off[:J], include_end_sites=sites,
                                 end_site_offsets=off[J:] if sites else None)
        cam = pts @ R.transpose(-1, -2) + t[:, None]
        s = _sum3(((cam - y) / fitter.sigma) ** 2)
        loss = (w * _rho(s, opt.loss, opt.loss_scale)).sum() - shape_model.log_prior(c)
        loss.backward()
        return loss

    optim.step(closure)
    return c.detach().cpu().numpy().astype(np.float64)


def _result(fitter: _Fitter, model: Any, decoder: Decoder, X, W, flagged, frames, z, R, t, f, pick, sk,
            coeffs, seconds: float, timings: dict[str, float]) -> FitResult:
    T = X.shape[0]
    dec = _final_decoder(fitter, decoder)
    with torch.no_grad():
        if isinstance(dec, PoolDecoder):
            dec.set_rows(pick)
        Y = dec.features(z)
        Rl, root = fitter.body.pose(Y)
        pts = fitter.body.points(Y)
        cam = pts @ R.transpose(-1, -2) + t[:, None]
        map_cam = cam
        Rroot = R @ Rl[:, 0]
        Rl = torch.cat([Rroot[:, None], Rl[:, 1:]], dim=1)
        root_cam = (R @ root[..., None])[..., 0] + t
        combined = getattr(fitter, "_combined", None)
        if combined is not None:
            Rl, root_cam = combined
            sk_t = fitter.body
            cam = forward_kinematics(sk_t.sk, Rl, root_cam, offsets=sk_t.offsets, include_end_sites=sk_t.sites,
                                     end_site_offsets=sk_t.site_offsets if sk_t.sites else None)
        lat = dec.all_latents(z) if hasattr(dec, "all_latents") else z
    # flagged frames: the nearest fitted frame's pose and transform
    fitted = frames.numpy()
    src = np.searchsorted(fitted, np.arange(T)).clip(0, len(fitted) - 1)
    left = (src - 1).clip(0)
    closer_left = np.abs(fitted[left] - np.arange(T)) < np.abs(fitted[src] - np.arange(T))
    src = np.where(closer_left, left, src)
    take = lambda a: a.detach().cpu().numpy().astype(np.float64)[src]  # noqa: E731
    obj = take(f)
    obj[flagged] = np.nan
    out = FitResult(
        joints=take(cam), map_joints=take(map_cam), local_rotations=take(Rl), root_translation=take(root_cam), rotation=take(R),
        translation=take(t), features=take(Y), latents={k: take(v) for k, v in lat.items()}, objective=obj,
        flagged=flagged.copy(), weights=W, start_index=pick.numpy()[src], skeleton=sk,
        shape_coefficients=None if coeffs is None else np.asarray(coeffs, dtype=np.float64),
        seconds=seconds, timings=timings,
    )
    if not np.isfinite(out.joints).all():
        raise RuntimeError("internal error: the fit produced non-finite joints")
    return out


def _yaw_align_pairs(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor, u: torch.Tensor):
    """Closed-form yaw alignment of paired poses: a, q (..., P, 3), w (..., P) -> (E, theta, a0)."""
    W = w.sum(-1).clamp_min(1e-12)
    a0 = (w.unsqueeze(-2) @ a).squeeze(-2) / W[..., None]
    q0 = (w.unsqueeze(-2) @ q).squeeze(-2) / W[..., None]
    ac, qc = a - a0[..., None, :], q - q0[..., None, :]
    qpar = (qc @ u)[..., None] * u
    qperp = qc - qpar
    qx = _cross_axis(u, qc)
    C = (w * _sum3(ac * qperp)).sum(-1)
    S = (w * _sum3(ac * qx)).sum(-1)
    theta = torch.atan2(S, C)
    E = (w * (_sum3(ac * ac) + _sum3(qc * qc))).sum(-1) - 2 * ((w * _sum3(ac * qpar)).sum(-1)
                                                                      + torch.sqrt(C * C + S * S))
    return E.clamp_min(0.0), theta, a0

