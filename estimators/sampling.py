"""Sampling-based uncertainty: emcee posteriors over fitted poses and over projected latents.

Pose posterior (:func:`sample_pose_posterior`)
----------------------------------------------
For every frame independently, the parameters ``theta`` are the latent variables of the motion prior
(the root latent, ``free="root"``, or every node's latent, ``free="all"``), the rigid transform model
frame -> camera (a yaw angle about the up axis, ``rotation="yaw"``, or a rotation vector,
``rotation="full"``, both relative to the MAP rotation; and a translation) and, with ``shape=True``, the
coefficients of the dog shape model. Unnormalised log posterior::

    log p(theta | x) = sum_j W_j log N3(x_j; R FK(decode(z))_j + t, diag(sigma^2))      ("gaussian")
                     | sum_j W_j log t3_nu(x_j; ..., diag(sigma^2))                     ("student_t")
                     + log p(z)             root N(0, I); with free="all" every internal node's predictive
                                            density of its children's latents (the tree as a prior)
                     [+ log p(shape)]       standard normal over the shape coefficients
                     [+ log |J_Haar|]       rotation="full": the Haar measure in exponential coordinates

The translation and yaw have flat priors. ``W`` is the per-joint weight: ``weights="confidence"``
(default; 0 for a missing joint, so the sample is the posterior under the stated noise model),
``"fit"`` (``W1 * W2 * confidence`` as :func:`estimators.fitting.fit_to_joints` weights the joints;
a tempered likelihood, over-confident where ``W1 > 1``), or an explicit ``(T, P)`` array.
``sigma`` is the noise scale in metres per camera axis; ``nu`` (``df``) the Student-t degrees of freedom
of a per-joint 3-D t density.

With ``free="all"``, ``tree_variance="exact"`` evaluates each internal node's predictive variance at the
sampled latents (:meth:`hgplvm.HGPLVM.latent_log_prior`; ``O(n^2)`` per walker for ``n`` training
frames); ``"map"`` holds it at its value at the MAP latents (:class:`estimators.decoding.TreeDecoder`'s
``set_reference``, the fitting code's approximation; ``O(n)``).

Start: :func:`estimators.fitting.fit_to_joints` (``loss="squared"``, the given ``sigma``), refined on the
exact log posterior with :func:`hgplvm.optim.batched_lbfgs`; walkers are drawn from the Laplace
approximation at that mode (Hessian by central differences of the gradient), shrunk by ``init_scale``.

Model error
-----------
The decoded pose is not the true pose: taken as exact (``model_error="none"``) the posterior is
over-confident, most of all for occluded joints, which only the tree holds. ``model_error=`` a
:class:`ModelError` adds the prior's measured error in the points: its second moment on seen points is
added to the noise of the visible joints, and the true joints given the parameters are the conditional
Gaussian around the decoded pose (:meth:`PosePosterior.linearise`); a frame with one occlusion group
unseen uses the joint residual covariance of fits with that group hidden. Measure it **leave-clips-out**
(:func:`leave_clips_out_model_error`, the default of the bench and ``hgplvm sample``): fold models
trained like the model under test, each without some training clips, are fitted to the clips they left
out, so the error is the one on unseen clips; frames inside the training clips are much easier.

Latent posterior (:func:`sample_latent_posterior`)
--------------------------------------------------
For new feature rows ``y*`` (with an optional mask of observed columns)::

    log p(z | y*) = sum_leaves log N(y*_obs | mean_leaf(z_leaf), var_leaf(z_leaf))  + log p_tree(z)

the objective of :meth:`hgplvm.HGPLVM.project`, started around its MAP.

Sampling
--------
One :class:`emcee.EnsembleSampler` per frame with ``vectorize=True``. The samplers of all frames advance
in lockstep: every log-probability request of every frame's sampler is gathered and evaluated in **one**
batched float64 torch call without gradients (``T x walkers / 2`` rows per call). Results: the chains,
emcee's acceptance fractions and integrated autocorrelation times (``get_autocorr_time``; flagged when
the chain is shorter than 50 of them), effective sample sizes ``walkers * (steps - burn) / tau``, and
from a thinned set of samples the posterior of every joint: mean, 3x3 covariance, per-axis standard
deviation, credible ellipsoids (Mahalanobis radius from chi-square with 3 degrees of freedom) and
per-axis central intervals. An optional HDF5 backend (emcee's; needs ``h5py``, the ``sampling`` extra)
stores each frame's chain as a group ``frame_<t>`` of one file while it runs.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import emcee
import numpy as np
import torch
from scipy import stats
from tqdm.auto import tqdm

from skeleton import forward_kinematics
from skeleton.rotations import axis_angle_to_matrix

from ._files import savez_atomic

__all__ = [
    "PosteriorSamples",
    "PosePosterior",
    "LatentPosterior",
    "sample_pose_posterior",
    "sample_latent_posterior",
    "run_ensemble",
    "ModelError",
    "estimate_model_error",
    "leave_clips_out_model_error",
    "leave_clips_out_folds",
    "credible_radius",
    "NOISE_MODELS",
    "MODEL_ERRORS",
]

#: Likelihoods of the pose posterior.
NOISE_MODELS = ("gaussian", "student_t")
#: Model-error terms of the pose posterior: none, or the leaf GPs' predictive variance, linearised.
MODEL_ERRORS = ("none", "gp")


def _psd_sqrt(C: torch.Tensor) -> torch.Tensor:
    """A square root ``L`` with ``L L^T = C`` of symmetric PSD matrices (..., k, k) (eigenvalues clipped at 0)."""
    w, V = torch.linalg.eigh(C)
    return V * w.clamp_min(0.0).sqrt()[..., None, :]

_DT = torch.float64


def credible_radius(level: float, dof: int = 3) -> float:
    """Mahalanobis radius of the central ``level`` credible ellipsoid of a ``dof``-dimensional Gaussian."""
    if not 0 < level < 1:
        raise ValueError(f"credible level must be in (0, 1), got {level}")
    return float(math.sqrt(stats.chi2.ppf(level, dof)))


# ================================================================================================ result
@dataclass(eq=False)
class PosteriorSamples:
    """Posterior samples of ``T`` independent frames and their summaries (numpy, metres).

    Attributes
    ----------
    kind : {"pose", "latent"}
    parameter_names : tuple of str, (n,)
        Names of the sampled parameters, e.g. ``"root[0]"``, ``"yaw"``, ``"t_x"``, ``"shape[1]"``.
    chain : (T, S, W, n)
        Stored ensemble states (every ``thin_by``-th step; burn-in included), ``W`` walkers.
    log_prob : (T, S, W)
        Their unnormalised log posterior.
    burn : int
        Stored states discarded as burn-in by every summary.
    start : (T, n)
        The mode the walkers started around (MAP).
    acceptance_fraction : (T, W)
        emcee's, per walker.
    autocorr_time : (T, n)
        emcee's integrated autocorrelation time of every parameter in *stored* steps (after burn-in).
    autocorr_reliable : (T,) bool
        Whether the post-burn chain is longer than 50 autocorrelation times (emcee's own criterion).
    joint_samples : (T, M, P, 3) or None
        Joint positions (camera space) of a thinned subset of post-burn samples (pose posterior).
    joint_mean : (T, P, 3) or None
    joint_cov : (T, P, 3, 3) or None
        Sample mean and covariance of every joint over ``joint_samples``.
    feature_mean, feature_var : (T, D) or None
        Latent posterior: posterior predictive mean and variance of every feature column (the variance of
        the decoded mean over samples plus the mean of the GP's predictive variance).
    info : dict
        Settings and timings: ``walkers``, ``steps``, ``thin_by``, ``seconds``, ``seconds_per_1000_steps``,
        ``sigma``, ``noise``, ``free``, ...
    """

    kind: str
    parameter_names: tuple[str, ...]
    chain: np.ndarray
    log_prob: np.ndarray
    burn: int
    start: np.ndarray
    acceptance_fraction: np.ndarray
    autocorr_time: np.ndarray
    autocorr_reliable: np.ndarray
    joint_samples: np.ndarray | None = None
    joint_mean: np.ndarray | None = None
    joint_cov: np.ndarray | None = None
    feature_mean: np.ndarray | None = None
    feature_var: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    # ---------------------------------------------------------------- shapes
    @property
    def num_frames(self) -> int:
        return int(self.chain.shape[0])

    @property
    def num_walkers(self) -> int:
        return int(self.chain.shape[2])

    @property
    def num_parameters(self) -> int:
        return int(self.chain.shape[3])

    @property
    def samples(self) -> np.ndarray:
        """``(T, (S - burn) * W, n)`` post-burn samples, walkers flattened."""
        c = self.chain[:, self.burn:]
        return c.reshape(c.shape[0], -1, c.shape[-1])

    @property
    def parameter_mean(self) -> np.ndarray:
        """``(T, n)`` posterior mean of the parameters."""
        return self.samples.mean(1)

    @property
    def parameter_cov(self) -> np.ndarray:
        """``(T, n, n)`` posterior covariance of the parameters."""
        s = self.samples
        d = s - s.mean(1, keepdims=True)
        return np.einsum("tsi,tsj->tij", d, d) / max(1, s.shape[1] - 1)

    @property
    def effective_sample_size(self) -> np.ndarray:
        """``(T, n)``: post-burn samples over the autocorrelation time, ``W * (S - burn) / tau``."""
        n = (self.chain.shape[1] - self.burn) * self.num_walkers
        return n / np.maximum(self.autocorr_time, 1.0)

    @property
    def mean_acceptance(self) -> np.ndarray:
        """``(T,)`` mean acceptance fraction over walkers."""
        return self.acceptance_fraction.mean(-1)

    # ---------------------------------------------------------------- joints
    def _need_joints(self) -> None:
        if self.joint_mean is None or self.joint_cov is None:
            raise ValueError("these samples have no joint positions (a latent posterior)")

    @property
    def joint_std(self) -> np.ndarray:
        """``(T, P, 3)`` posterior standard deviation of every joint coordinate (m)."""
        self._need_joints()
        return np.sqrt(np.clip(np.diagonal(self.joint_cov, axis1=-2, axis2=-1), 0.0, None))

    @property
    def joint_spread(self) -> np.ndarray:
        """``(T, P)`` RMS radius of every joint's posterior cloud, ``sqrt(trace(cov))`` (m)."""
        self._need_joints()
        return np.sqrt(np.clip(np.trace(self.joint_cov, axis1=-2, axis2=-1), 0.0, None))

    def credible_ellipsoids(self, level: float = 0.9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Central ``level`` ellipsoid of every joint: centre ``(T, P, 3)``, semi-axis lengths ``(T, P, 3)``
        (m) and axis directions ``(T, P, 3, 3)`` (columns), from the sample covariance and the chi-square
        (3 dof) radius."""
        self._need_joints()
        assert self.joint_mean is not None and self.joint_cov is not None
        w, V = np.linalg.eigh(self.joint_cov)
        r = credible_radius(level)
        return self.joint_mean, r * np.sqrt(np.clip(w, 0.0, None)), V

    def joint_intervals(self, level: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
        """Central per-axis ``level`` intervals of every joint coordinate: lower, upper ``(T, P, 3)``."""
        if self.joint_samples is None:
            raise ValueError("these samples have no joint samples (a latent posterior)")
        a = 0.5 * (1 - level)
        lo, hi = np.quantile(self.joint_samples, [a, 1 - a], axis=1)
        return lo, hi

    def inside(self, truth: Any, level: float = 0.9, region: str = "ellipsoid") -> np.ndarray:
        """Whether true positions lie in their credible regions.

        Parameters
        ----------
        truth : (T, P, 3)
            Metres, the camera space of the samples.
        region : {"ellipsoid", "axes"}
            ``"ellipsoid"``: ``(T, P)`` Mahalanobis distance within :func:`credible_radius`;
            ``"axes"``: ``(T, P, 3)`` every coordinate within its central per-axis interval.
        """
        self._need_joints()
        assert self.joint_mean is not None and self.joint_cov is not None
        g = np.asarray(truth, dtype=np.float64)
        if g.shape != self.joint_mean.shape:
            raise ValueError(f"truth must have shape {self.joint_mean.shape}, got {g.shape}")
        if region == "axes":
            lo, hi = self.joint_intervals(level)
            return (g >= lo) & (g <= hi)
        if region != "ellipsoid":
            raise ValueError(f"region must be 'ellipsoid' or 'axes', got {region!r}")
        d = g - self.joint_mean
        cov = self.joint_cov + 1e-18 * np.eye(3)
        m2 = np.einsum("tpi,tpi->tp", d, np.linalg.solve(cov, d[..., None])[..., 0])
        return m2 <= credible_radius(level) ** 2

    # ---------------------------------------------------------------- text / io
    def summary(self, names: Sequence[str] | None = None) -> str:
        """A printable summary: sampler diagnostics per frame and, for poses, the joints' spread."""
        tau = self.autocorr_time
        ess = self.effective_sample_size
        lines = [
            f"{self.kind} posterior: {self.num_frames} frame(s), {self.num_parameters} parameters, "
            f"{self.num_walkers} walkers x {self.info.get('steps', '?')} steps (thin_by "
            f"{self.info.get('thin_by', 1)}, burn {self.burn} stored), "
            f"{self.info.get('seconds', float('nan')):.1f} s",
            f"{'frame':>6} {'accept':>7} {'tau min':>8} {'tau max':>8} {'ESS min':>8} {'reliable':>9}",
        ]
        for t in range(self.num_frames):
            lines.append(f"{t:>6} {self.mean_acceptance[t]:>7.3f} {tau[t].min():>8.1f} {tau[t].max():>8.1f} "
                         f"{ess[t].min():>8.0f} {bool(self.autocorr_reliable[t])!s:>9}")
        if self.joint_mean is not None:
            sp = self.joint_spread.mean(0) * 1000
            P = sp.shape[0]
            nm = list(names) if names is not None else [f"p{j}" for j in range(P)]
            lines.append("joint RMS spread (mm, mean over frames): " +
                         ", ".join(f"{nm[j]} {sp[j]:.1f}" for j in range(P)))
        return "\n".join(lines)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write every array and the info (JSON) to an ``.npz``, atomically (temp file, then rename)."""
        import json

        arrays: dict[str, Any] = {
            "kind": np.array(self.kind), "parameter_names": np.array(self.parameter_names),
            "chain": self.chain, "log_prob": self.log_prob, "burn": np.array(self.burn),
            "start": self.start, "acceptance_fraction": self.acceptance_fraction,
            "autocorr_time": self.autocorr_time, "autocorr_reliable": self.autocorr_reliable,
            "effective_sample_size": self.effective_sample_size,
            "info": np.array(json.dumps(_jsonable(self.info))),
        }
        for k in ("joint_samples", "joint_mean", "joint_cov", "feature_mean", "feature_var"):
            v = getattr(self, k)
            if v is not None:
                arrays[k] = v
        if self.joint_mean is not None:
            arrays["joint_std"] = self.joint_std
        savez_atomic(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PosteriorSamples:
        """Read a file written by :meth:`save`."""
        import json

        with np.load(path, allow_pickle=False) as f:
            get = lambda k: f[k] if k in f.files else None  # noqa: E731
            return cls(
                kind=str(f["kind"]), parameter_names=tuple(str(s) for s in f["parameter_names"]),
                chain=f["chain"], log_prob=f["log_prob"], burn=int(f["burn"]), start=f["start"],
                acceptance_fraction=f["acceptance_fraction"], autocorr_time=f["autocorr_time"],
                autocorr_reliable=f["autocorr_reliable"], joint_samples=get("joint_samples"),
                joint_mean=get("joint_mean"), joint_cov=get("joint_cov"), feature_mean=get("feature_mean"),
                feature_var=get("feature_var"), info=json.loads(str(f["info"])),
            )


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


# ================================================================================================ model error
@dataclass(frozen=True, eq=False)
class ModelError:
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
            raise ValueError(f"ModelError.covariance must be (3P, 3P), got {c.shape}")
        if (self.hidden is None) != (self.hidden_points is None):
            raise ValueError("ModelError.hidden and hidden_points go together")
        if self.hidden is not None:
            P = c.shape[0] // 3
            h, hp = np.asarray(self.hidden), np.asarray(self.hidden_points)
            if h.ndim != 3 or h.shape[1:] != c.shape or hp.shape != (h.shape[0], P) or hp.dtype != bool:
                raise ValueError(f"ModelError.hidden must be (G, {3 * P}, {3 * P}) and hidden_points (G, {P}) "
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
        savez_atomic(path, covariance=self.covariance, info=np.array(json.dumps(_jsonable(self.info))), **extra)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ModelError:
        import json

        with np.load(path, allow_pickle=False) as f:
            occ = np.asarray(f["occluded"], dtype=np.float64) if "occluded" in f.files else None
            hid = np.asarray(f["hidden"], dtype=np.float64) if "hidden" in f.files else None
            hp = np.asarray(f["hidden_points"], dtype=bool) if "hidden_points" in f.files else None
            return cls(np.asarray(f["covariance"], dtype=np.float64), occ, json.loads(str(f["info"])), hid, hp)

    @classmethod
    def pool(cls, errors: Sequence[ModelError]) -> ModelError:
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
            raise ValueError("every pooled ModelError needs info['frames'] > 0")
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
        if all(e.hidden is not None for e in errors):
            hp = np.asarray(errors[0].hidden_points)
            if any(not np.array_equal(e.hidden_points, hp) for e in errors):
                raise ValueError("pooled model errors must share their occlusion groups")
            m = np.array([e.info["hidden_frames"] for e in errors], dtype=np.float64)  # (F, G)
            hid = np.einsum("fg,fgij->gij", m, np.stack([e.hidden for e in errors])) / m.sum(0)[:, None, None]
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


def estimate_model_error(model: Any, motions: Sequence[Any], *, include_end_sites: bool = True,
                         free: str = "all", sigma: Any = (0.02, 0.02, 0.04),
                         occlusion_groups: Sequence[Sequence[str]] | None = None, parts: Mapping[str, Any] | None = None,
                         allow_training_clips: bool = False, progress: bool = False,
                         **fit_options: Any) -> ModelError:
    """Measure the prior's error in the points on motions it was **not** trained on.

    Every frame's true points (forward kinematics, world frame) are fitted without noise by
    :func:`estimators.fitting.fit_to_joints` (``loss="squared"``, ``free``, ``sigma``); the residuals
    ``truth - fit``, rotated into the model frame by the fit's rotation, give the second moment
    :attr:`ModelError.covariance`. With ``occlusion_groups`` (default: each of the four legs), every frame
    is fitted a second time with one group hidden (the groups in turn): the hidden points' residuals give
    :attr:`ModelError.occluded`, all points' residuals of the frames hiding group ``g`` give
    :attr:`ModelError.hidden` ``[g]``.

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
    from .fitting import fit_to_joints
    from .simulate import LEGS, point_parts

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
                         sk.end_site_parents if P > sk.num_joints else [])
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
    return ModelError(cov, occ_cov, info, hid, hp)


def leave_clips_out_model_error(folds: Sequence[tuple[Any, Sequence[Any]]], *, progress: bool = False,
                                **options: Any) -> ModelError:
    """The prior's error on **unseen clips**, measured by leaving whole training clips out (cross-validation).

    Each fold is ``(model_k, clips_k)``: a model trained the same way as the model under test but without
    the training clips ``clips_k``, and those clips (e.g. every 10th frame). Each fold's model is fitted to
    its own left-out clips (:func:`estimate_model_error`; a clip the fold's model was trained on is refused),
    and the second moments of all folds are pooled (:meth:`ModelError.pool`). With ``K`` folds over all the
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
    from .dog import DogModel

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
    out = ModelError.pool(errs)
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
    from .dog import DogModel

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


# ================================================================================================ posteriors
class _Posterior:
    """A batched log posterior over ``T`` frames: ``log_prob(theta (M, n), frames (M,)) -> (M,)``."""

    names: tuple[str, ...]
    num_frames: int

    @property
    def ndim(self) -> int:
        return len(self.names)

    def log_prob(self, theta: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def log_prob_numpy(self, theta: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Float64, no gradients; non-finite values become ``-inf``."""
        with torch.no_grad():
            lp = self.log_prob(torch.as_tensor(theta, dtype=_DT), torch.as_tensor(frames, dtype=torch.int64))
        lp = lp.detach().cpu().numpy().astype(np.float64)
        return np.where(np.isfinite(lp), lp, -np.inf)


class PosePosterior(_Posterior):
    """The pose posterior of ``T`` frames (see the module docstring); parameters per frame ``(n,)``.

    Parameters
    ----------
    model
        An :class:`estimators.dog.DogModel` with an H-GPLVM prior (any tree with one root).
    joints : (T, P, 3)
        Camera-space observations, metres; NaN for a missing joint (its weight must be 0).
    weights : (T, P)
        Per-joint weight of the likelihood (0 for missing joints).
    latents : dict str -> (T, q)
        MAP latents of every node (:attr:`estimators.fitting.FitResult.latents`).
    rotation, translation : (T, 3, 3), (T, 3)
        MAP rigid transform (model frame -> camera); the sampled rotation is relative to ``rotation``.
    sigma : float or (3,)
        Noise scale per camera axis (m).
    noise, df
        ``"gaussian"`` or ``"student_t"`` with ``df`` degrees of freedom.
    free : {"root", "all"}
    rotation_mode : {"yaw", "full", "fixed"}
        Sampled rotation: a yaw about ``up``, a rotation vector, or none (rotation and translation fixed).
    tree_variance : {"exact", "map"}
        See the module docstring (``free="all"`` only).
    skeleton
        The skeleton (default the model's; the shape model scales its bones when ``shape_model`` is given).
    shape_model, shape_coefficients : ShapeModel, (K,)
        Sample the shape coefficients too, started at ``shape_coefficients``.
    up : (3,)
        The camera's up axis (yaw sampling).
    """

    def __init__(self, model: Any, joints: Any, weights: Any, latents: Mapping[str, Any], rotation: Any,
                 translation: Any, *, sigma: Any = (0.02, 0.02, 0.04), noise: str = "gaussian", df: float = 4.0,
                 free: str = "all", rotation_mode: str = "yaw", tree_variance: str = "exact",
                 skeleton: Any = None, shape_model: Any = None, shape_coefficients: Any = None,
                 up: Any = (0.0, 1.0, 0.0), model_error: Any = "none") -> None:
        from hgplvm import HGPLVM

        from .decoding import TreeDecoder

        prior = model.prior
        if not isinstance(prior, HGPLVM):
            raise ValueError(f"the pose posterior needs an H-GPLVM prior, got {type(prior).__name__}")
        if free not in ("root", "all"):
            raise ValueError(f"free must be 'root' or 'all', got {free!r}")
        if rotation_mode not in ("yaw", "full", "fixed"):
            raise ValueError(f"rotation must be 'yaw', 'full' or 'fixed', got {rotation_mode!r}")
        if tree_variance not in ("exact", "map"):
            raise ValueError(f"tree_variance must be 'exact' or 'map', got {tree_variance!r}")
        if noise not in NOISE_MODELS:
            raise ValueError(f"noise must be one of {NOISE_MODELS}, got {noise!r}")
        if noise == "student_t" and not df > 0:
            raise ValueError(f"df must be positive, got {df}")
        self._model_occ: torch.Tensor | None = None
        self._model_hidden: torch.Tensor | None = None
        self._hidden_points: torch.Tensor | None = None
        if isinstance(model_error, ModelError):
            if model_error.occluded is not None:
                self._model_occ = torch.as_tensor(model_error.occluded, dtype=_DT)
            if model_error.hidden is not None:
                self._model_hidden = torch.as_tensor(model_error.hidden, dtype=_DT)
                self._hidden_points = torch.as_tensor(np.asarray(model_error.hidden_points, dtype=bool))
            model_error = model_error.covariance
        if not isinstance(model_error, str):
            cov_m = np.asarray(model_error, dtype=np.float64)
            self._model_cov: torch.Tensor | None = torch.as_tensor(cov_m, dtype=_DT)
            model_error = "empirical"
        else:
            self._model_cov = None
            if model_error not in MODEL_ERRORS:
                raise ValueError(f"model_error must be one of {MODEL_ERRORS} or a ModelError, got {model_error!r}")
        if model_error != "none" and noise != "gaussian":
            raise ValueError(f"model_error={model_error!r} needs the Gaussian likelihood (noise='gaussian')")
        self.model_error = model_error
        self._lin: dict[str, torch.Tensor] | None = None  # the linearisation of model_error="gp"
        self.model, self.prior, self.layout = model, prior, model.layout
        self.free, self.rotation_mode, self.tree_variance = free, rotation_mode, tree_variance
        self.noise, self.df = noise, float(df)
        self.sk = model.skeleton if skeleton is None else skeleton
        X = np.asarray(joints, dtype=np.float64)
        if X.ndim == 2:
            X = X[None]
        J, E = self.sk.num_joints, self.sk.num_end_sites
        if X.ndim != 3 or X.shape[-1] != 3 or X.shape[1] not in (J, J + E):
            raise ValueError(f"joints must be (T, P, 3) with P = {J} or {J + E}, got {X.shape}")
        T, P = X.shape[:2]
        W = np.asarray(weights, dtype=np.float64)
        if W.shape != (T, P):
            raise ValueError(f"weights must have shape {(T, P)}, got {W.shape}")
        if not np.isfinite(W).all() or (W < 0).any():
            raise ValueError("weights must be finite and non-negative")
        missing = ~np.isfinite(X).all(-1)
        if (W[missing] > 0).any():
            t, j = np.argwhere(missing & (W > 0))[0]
            raise ValueError(f"joint {j} of frame {t} is missing (NaN) but has a positive weight")
        sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (3,)).copy()
        if not (np.isfinite(sig).all() and (sig > 0).all()):
            raise ValueError(f"sigma must be positive (m, per axis), got {sigma}")
        self.num_frames, self.num_points = T, P
        if self._model_cov is not None and tuple(self._model_cov.shape) != (3 * P, 3 * P):
            raise ValueError(f"the model-error covariance must be ({3 * P}, {3 * P}) for {P} points, "
                             f"got {tuple(self._model_cov.shape)}")
        if self._model_occ is not None and tuple(self._model_occ.shape) != (P, 3, 3):
            raise ValueError(f"the model error's occluded blocks must be ({P}, 3, 3), got "
                             f"{tuple(self._model_occ.shape)}")
        self.sites = P > J
        self.y = torch.as_tensor(np.nan_to_num(X, nan=0.0), dtype=_DT)
        self.w = torch.as_tensor(W, dtype=_DT)
        self.sigma = torch.as_tensor(sig, dtype=_DT)
        self.R0 = torch.as_tensor(np.asarray(rotation, dtype=np.float64).reshape(T, 3, 3), dtype=_DT)
        self.t0 = torch.as_tensor(np.asarray(translation, dtype=np.float64).reshape(T, 3), dtype=_DT)
        u = torch.as_tensor(np.asarray(up, dtype=np.float64).reshape(3), dtype=_DT)
        if not float(u.norm()) > 0:
            raise ValueError(f"up must be a non-zero 3-vector, got {up}")
        self.u = u / u.norm()
        self.decoder = TreeDecoder(prior, free, prior_variance="reference")
        self.root = self.decoder.root
        missing_nodes = [n for n in self.decoder.dims if n not in latents]
        if missing_nodes:
            raise ValueError(f"latents lack the nodes {missing_nodes} (free={free!r})")
        self.z0 = {n: torch.as_tensor(np.asarray(latents[n], dtype=np.float64).reshape(T, -1), dtype=_DT)
                   for n in self.decoder.dims}
        for n, v in self.z0.items():
            if v.shape[1] != self.decoder.dims[n]:
                raise ValueError(f"latent of node {n!r} must be (T, {self.decoder.dims[n]}), got {tuple(v.shape)}")
        if free == "all" and tree_variance == "map":
            self.decoder.set_reference(self.z0)
        self.shape_model = shape_model
        self.offsets = torch.as_tensor(self.sk.offsets.copy(), dtype=_DT)
        self.site_offsets = torch.as_tensor(self.sk.end_site_offsets.copy(), dtype=_DT)
        names: list[str] = []
        for n, q in self.decoder.dims.items():
            names += [f"{n}[{k}]" for k in range(q)]
        self.nlat = len(names)
        self.nrot = {"yaw": 1, "full": 3, "fixed": 0}[rotation_mode]
        names += {"yaw": ["yaw"], "full": ["rot_x", "rot_y", "rot_z"], "fixed": []}[rotation_mode]
        self.ntr = 0 if rotation_mode == "fixed" else 3
        names += ["t_x", "t_y", "t_z"][: self.ntr]
        self.nshape = 0
        self.c0 = None
        if shape_model is not None:
            self.nshape = int(shape_model.num_components)
            c0 = np.zeros(self.nshape) if shape_coefficients is None else np.asarray(shape_coefficients, float)
            if c0.shape != (self.nshape,):
                raise ValueError(f"shape_coefficients must have shape ({self.nshape},), got {c0.shape}")
            self.c0 = c0
            names += [f"shape[{k}]" for k in range(self.nshape)]
        self.names = tuple(names)
        if noise == "gaussian":
            self._const = -(float(torch.log(self.sigma).sum()) + 1.5 * math.log(2 * math.pi))
        else:
            nu = self.df
            self._const = (math.lgamma((nu + 3) / 2) - math.lgamma(nu / 2) - 1.5 * math.log(nu * math.pi)
                           - float(torch.log(self.sigma).sum()))

    # ---------------------------------------------------------------- packing
    def start(self) -> np.ndarray:
        """``(T, n)`` the parameters of the given MAP."""
        parts = [self.z0[n] for n in self.decoder.dims]
        T = self.num_frames
        parts.append(torch.zeros(T, self.nrot, dtype=_DT))
        if self.ntr:
            parts.append(self.t0)
        if self.nshape:
            parts.append(torch.as_tensor(np.broadcast_to(self.c0, (T, self.nshape)).copy(), dtype=_DT))
        return torch.cat(parts, 1).numpy()

    def unpack(self, theta: torch.Tensor, frames: torch.Tensor):
        """Latents dict, rotation (M, 3, 3), translation (M, 3), shape coefficients (M, K) or None."""
        z, s = {}, 0
        for n, q in self.decoder.dims.items():
            z[n] = theta[:, s:s + q]
            s += q
        R0 = self.R0[frames]
        if self.rotation_mode == "yaw":
            R = axis_angle_to_matrix(theta[:, s:s + 1] * self.u) @ R0
        elif self.rotation_mode == "full":
            R = axis_angle_to_matrix(theta[:, s:s + 3]) @ R0
        else:
            R = R0
        s += self.nrot
        t = theta[:, s:s + 3] if self.ntr else self.t0[frames]
        s += self.ntr
        c = theta[:, s:s + self.nshape] if self.nshape else None
        return z, R, t, c

    def _tree_log_prior(self, z: dict[str, torch.Tensor], frames: torch.Tensor) -> torch.Tensor:
        if self.free == "root" or self.tree_variance == "map":
            dec = self.decoder.subset(frames) if self.free == "all" else self.decoder
            return -dec.neg_log_prior(z)
        return self.prior.latent_log_prior(z)

    def joints(self, theta: Any, frames: Any) -> torch.Tensor:
        """``(M, P, 3)`` camera-space joints of parameters ``theta`` (M, n) of frames ``frames`` (M,)."""
        theta = torch.as_tensor(theta, dtype=_DT)
        frames = torch.as_tensor(frames, dtype=torch.int64)
        z, R, t, c = self.unpack(theta, frames)
        return self._points(z, R, t, c)

    def _points(self, z, R, t, c) -> torch.Tensor:
        return self._points_from_features(self.decoder.features(z), R, t, c)

    # ---------------------------------------------------------------- model error (linearised GP variance)
    def linearise(self, theta: Any) -> None:
        """Fix the model-error covariance of ``model_error="gp"`` at parameters ``theta`` (T, n).

        Features ``y = mean(z) + e`` with ``e ~ N(0, diag(v))``, ``v`` the leaves' predictive variance
        (noise included) at ``theta``'s leaf latents; linearised, the points get the covariance
        ``S = A diag(v) A^T`` with ``A`` the Jacobian of the camera-space points in the features (at
        ``theta``). The likelihood of the visible coordinates becomes ``N(x_o; mu_o, S_oo + N_o)``, with
        ``N`` the noise (``sigma^2 / W`` per joint); the true points given the parameters are Gaussian with
        mean ``mu + S_{:,o} (S_oo + N_o)^-1 (x_o - mu_o)`` and covariance ``S - S_{:,o} (S_oo + N_o)^-1 S_{o,:}``.
        """
        if self.model_error == "none":
            self._lin = None
            return
        th = torch.as_tensor(np.asarray(theta, dtype=np.float64), dtype=_DT)
        T = self.num_frames
        frames = torch.arange(T)
        z, R, t, c = self.unpack(th, frames)
        P = self.num_points
        if self._model_cov is not None:  # empirical, model frame -> camera with the rotation at theta
            C = self._model_cov.reshape(P, 3, P, 3)
            C = C.expand(T, P, 3, P, 3).clone()
            unseen = self.w <= 0
            done = torch.zeros(T, dtype=torch.bool)
            if self._model_hidden is not None:  # a whole occlusion group unseen: that group's joint residual
                assert self._hidden_points is not None
                for f in torch.nonzero(unseen.any(1)).flatten().tolist():
                    g = torch.nonzero((self._hidden_points == unseen[f]).all(1)).flatten()
                    if g.numel():
                        C[f] = self._model_hidden[int(g[0])].reshape(P, 3, P, 3)
                        done[f] = True
            if self._model_occ is not None:  # other unseen points: their hidden-part residual, uncorrelated
                for f, j in torch.nonzero(unseen & ~done[:, None]).tolist():
                    if torch.isfinite(self._model_occ[j]).all():
                        C[f, j, :, :, :] = 0.0
                        C[f, :, :, j, :] = 0.0
                        C[f, j, :, j, :] = self._model_occ[j]
            S = torch.einsum("tia,tpasb,tjb->tpisj", R.detach(), C, R.detach()).reshape(T, 3 * P, 3 * P)
        else:
            with torch.no_grad():
                lat = self.decoder.all_latents(z)
                _, v = self.prior.decode_latents(lat, with_var=True)
                Y0 = self.decoder.features(z)
            assert v is not None
            with torch.enable_grad():
                Yv = Y0.detach().clone().requires_grad_(True)
                cam = self._points_from_features(Yv, R.detach(), t.detach(), None if c is None else c.detach())
                flat = cam.reshape(T, 3 * P)
                A = torch.stack([torch.autograd.grad(flat[:, k].sum(), Yv, retain_graph=k < 3 * P - 1)[0]
                                 for k in range(3 * P)], 1)  # (T, 3P, D)
            S = (A * v[:, None, :]) @ A.transpose(1, 2)  # (T, 3P, 3P)
        S = 0.5 * (S + S.transpose(1, 2))
        noise = (self.sigma**2).repeat(P)  # (3P,)
        w = self.w.repeat_interleave(3, dim=1)  # (T, 3P)
        Q = torch.zeros(T, 3 * P, 3 * P, dtype=_DT)
        cond = torch.empty(T, 3 * P, 3 * P, dtype=_DT)
        for f in range(T):
            o = torch.nonzero(w[f] > 0).squeeze(1)
            Soo = S[f][o][:, o] + torch.diag(noise[o] / w[f, o])
            L = torch.linalg.cholesky(Soo)
            Qo = torch.cholesky_inverse(L)
            Q[f][o.unsqueeze(1), o.unsqueeze(0)] = Qo
            G = S[f] @ Q[f]
            cond[f] = S[f] - G @ S[f]
        cond = 0.5 * (cond + cond.transpose(1, 2))
        self._lin = {"Q": Q, "S": S, "cond": cond, "cond_sqrt": _psd_sqrt(cond)}

    def _points_from_features(self, Y, R, t, c) -> torch.Tensor:
        Rl, root = self.layout.from_features(Y)
        if c is None:
            off, soff = self.offsets, self.site_offsets
        else:
            o = self.shape_model.offsets(c, self.sk, include_end_sites=True)
            off, soff = o[..., : self.sk.num_joints, :], o[..., self.sk.num_joints:, :]
        pts = forward_kinematics(self.sk, Rl, root, offsets=off, include_end_sites=self.sites,
                                 end_site_offsets=soff if self.sites else None)
        return pts @ R.transpose(-1, -2) + t[:, None, :]

    @property
    def uses_model_error(self) -> bool:
        return self.model_error != "none" and self._lin is not None

    def true_points(self, theta: Any, frames: Any, rng: np.random.Generator | None = None) -> torch.Tensor:
        """``(M, P, 3)`` draws of the true points given parameters (model error: the conditional Gaussian;
        without: the decoded points themselves)."""
        theta = torch.as_tensor(theta, dtype=_DT)
        frames = torch.as_tensor(frames, dtype=torch.int64)
        mu = self.joints(theta, frames)
        if not self.uses_model_error:
            return mu
        assert self._lin is not None
        M, P = mu.shape[:2]
        r = ((self.y[frames] - mu) * (self.w[frames] > 0)[..., None]).reshape(M, 3 * P)
        gain = self._lin["S"][frames] @ self._lin["Q"][frames]
        mean = mu.reshape(M, 3 * P) + (gain @ r[..., None])[..., 0]
        rng = rng or np.random.default_rng(0)
        xi = torch.as_tensor(rng.standard_normal((M, 3 * P)), dtype=_DT)
        Lc = self._lin["cond_sqrt"][frames]  # (M, 3P, 3P)
        return (mean + (Lc @ xi[..., None])[..., 0]).reshape(M, P, 3)

    def log_prob(self, theta: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Unnormalised log posterior ``(M,)`` of parameters ``theta`` (M, n) of frames ``frames`` (M,)."""
        z, R, t, c = self.unpack(theta, frames)
        cam = self._points(z, R, t, c)
        w = self.w[frames]
        if self.uses_model_error:
            assert self._lin is not None
            M, P = cam.shape[:2]
            r = ((cam - self.y[frames]) * (w > 0)[..., None]).reshape(M, 3 * P)
            keys, counts = torch.unique_consecutive(frames, return_counts=True)
            Q = self._lin["Q"]
            quad = torch.cat([((rb @ Q[k]) * rb).sum(-1)
                              for k, rb in zip(keys.tolist(), torch.split(r, counts.tolist()), strict=True)])
            lp = -0.5 * quad + self._tree_log_prior(z, frames)
        else:
            r = (cam - self.y[frames]) / self.sigma
            s = (r * r).sum(-1)
            if self.noise == "gaussian":
                ll = -0.5 * s
            else:
                ll = -0.5 * (self.df + 3) * torch.log1p(s / self.df)
            lp = (w * (ll + self._const)).sum(-1) + self._tree_log_prior(z, frames)
        if self.nshape:
            lp = lp + self.shape_model.log_prior(c)
        if self.rotation_mode == "full":  # Haar measure in exponential coordinates
            a = theta[:, self.nlat:self.nlat + 3].norm(dim=-1)
            a2 = (a * a).clamp_min(1e-300)
            jac = torch.where(a < 1e-4, 1 - a * a / 12, 2 * (1 - torch.cos(a)) / a2)
            lp = lp + torch.log(jac.clamp_min(1e-300)) + torch.where(a < math.pi, 0.0, -math.inf)
        return lp


class LatentPosterior(_Posterior):
    """The posterior of latents given new feature rows (see the module docstring).

    Parameters
    ----------
    model
        A trained :class:`hgplvm.HGPLVM` (or an :class:`estimators.dog.DogModel` holding one).
    Y : (T, D)
        New rows in Y's units; unobserved entries may be NaN.
    mask : (T, D) or (D,) bool, optional
        True where observed (default: every finite entry).
    free : {"all", "root"}
        Every node's latent (the tree as the prior), or the root's with every other node decoded.
    root
        The root to sample under (models with several roots).
    """

    def __init__(self, model: Any, Y: Any, mask: Any = None, *, free: str = "all", root: str | None = None) -> None:
        from hgplvm import HGPLVM

        prior = getattr(model, "prior", model)
        if not isinstance(prior, HGPLVM):
            raise ValueError(f"the latent posterior needs an hgplvm.HGPLVM, got {type(prior).__name__}")
        if free not in ("all", "root"):
            raise ValueError(f"free must be 'all' or 'root', got {free!r}")
        self.prior, self.free = prior, free
        Yt = np.asarray(Y, dtype=np.float64)
        if Yt.ndim == 1:
            Yt = Yt[None]
        D = prior.num_columns
        if Yt.ndim != 2 or Yt.shape[1] != D:
            raise ValueError(f"Y must be (T, {D}), got shape {Yt.shape}")
        if mask is None:
            m = np.isfinite(Yt)
        else:
            m = np.asarray(mask)
            if m.dtype != bool:
                raise ValueError(f"mask must be boolean (True = observed), got dtype {m.dtype}")
            m = np.broadcast_to(m, Yt.shape).copy() if m.shape in ((D,), Yt.shape) else None
            if m is None:
                raise ValueError(f"mask must have shape ({D},) or {Yt.shape}")
        bad = m & ~np.isfinite(Yt)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise ValueError(f"Y has a non-finite observed value at row {r}, column {c} (mask it out)")
        if not m.any(1).all():
            raise ValueError(f"row {int(np.flatnonzero(~m.any(1))[0])} of Y has no observed column")
        self.root = prior._pick_root(root)
        self.num_frames = Yt.shape[0]
        self.mask = torch.as_tensor(m)
        Yn = (torch.as_tensor(np.nan_to_num(Yt), dtype=_DT) - prior.Y_mean) / prior.Y_scale
        self.Yn = torch.where(self.mask, Yn, torch.zeros_like(Yn))
        self.nodes = [self.root] if free == "root" else prior._below(self.root)
        self.dims = {n: prior.nodes[n].latent_dim for n in self.nodes}
        self.names = tuple(f"{n}[{k}]" for n, q in self.dims.items() for k in range(q))

    def unpack(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        z, s = {}, 0
        for n, q in self.dims.items():
            z[n] = theta[:, s:s + q]
            s += q
        if self.free == "root":
            z = self.prior.decode(z[self.root], root=self.root, with_var=False).latents
        return z

    def log_prob(self, theta: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Unnormalised log posterior ``(M,)`` of latents ``theta`` (M, n) of rows ``frames`` (M,)."""
        prior = self.prior
        z = self.unpack(theta)
        if self.free == "root":
            xr = z[self.root]
            lp = torch.zeros(xr.shape[:-1], dtype=xr.dtype)
            if prior.spec.root_prior != "none":
                lp = lp - 0.5 * (xr * xr).sum(-1) - 0.5 * xr.shape[-1] * math.log(2 * math.pi)
        else:
            lp = prior.latent_log_prior(z, root=self.root)
        posts = prior.posteriors()
        Yn, m = self.Yn[frames], self.mask[frames]
        for leaf in prior.spec.leaves:
            if leaf not in z:
                continue
            cols = prior.leaf_columns(leaf)
            lp = lp + prior.nodes[leaf].predictive_log_density(posts[leaf], z[leaf], Yn[:, cols], m[:, cols])
        return lp

    def features(self, theta: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoded mean and predictive variance ``(M, D)`` (Y units) of latents ``theta`` (M, n)."""
        with torch.no_grad():
            mean, var = self.prior.decode_latents(self.unpack(torch.as_tensor(theta, dtype=_DT)))
        assert var is not None
        return mean, var


# ================================================================================================ sampling
class _LockedHDFBackend(emcee.backends.HDFBackend):
    """emcee's HDF5 backend with a process-wide lock around its writes (samplers run in threads)."""

    _lock = threading.Lock()

    def reset(self, nwalkers, ndim):  # type: ignore[override]
        with self._lock:
            return super().reset(nwalkers, ndim)

    def grow(self, ngrow, blobs):  # type: ignore[override]
        with self._lock:
            return super().grow(ngrow, blobs)

    def save_step(self, state, accepted):  # type: ignore[override]
        with self._lock:
            return super().save_step(state, accepted)


def _hdf5_available() -> None:
    if importlib.util.find_spec("h5py") is None:
        raise ImportError("the HDF5 backend needs h5py: install the 'sampling' extra, "
                          "pip install 'hgplvm[sampling]' (or pip install h5py)")


class _Lockstep:
    """Gathers the log-probability requests of the samplers of ``T`` frames and evaluates them together.

    Each frame's sampler runs in its own thread; a request waits until every frame still running has
    submitted one, then all are evaluated in one batched call. Frames that finish leave the batch, so
    samplers may make different numbers of calls (any emcee move).
    """

    def __init__(self, posterior: _Posterior, T: int) -> None:
        self.post, self.T = posterior, T
        self.cv = threading.Condition()
        self.pending: dict[int, np.ndarray] = {}
        self.results: dict[int, np.ndarray] = {}
        self.active = T
        self.error: BaseException | None = None
        self.calls = 0

    def _evaluate(self) -> None:  # called with the lock held
        keys = sorted(self.pending)
        coords = [np.asarray(self.pending[k], dtype=np.float64) for k in keys]
        self.pending.clear()
        sizes = [c.shape[0] for c in coords]
        frames = np.repeat(np.asarray(keys, dtype=np.int64), sizes)
        try:
            lp = self.post.log_prob_numpy(np.concatenate(coords), frames)
        except BaseException as e:  # noqa: BLE001 - handed to every waiting thread
            self.error = e
            self.cv.notify_all()
            raise
        for k, v in zip(keys, np.split(lp, np.cumsum(sizes)[:-1]), strict=True):
            self.results[k] = v
        self.calls += 1
        self.cv.notify_all()

    def _check(self) -> None:
        if self.error is not None:
            raise RuntimeError("another frame's log-probability evaluation failed") from self.error

    def function(self, t: int):
        def log_prob(coords: np.ndarray) -> np.ndarray:
            with self.cv:
                self._check()
                self.pending[t] = coords
                if len(self.pending) == self.active:
                    self._evaluate()
                while t not in self.results:
                    self._check()
                    self.cv.wait()
                return self.results.pop(t)

        return log_prob

    def finish(self, error: BaseException | None = None) -> None:
        with self.cv:
            self.active -= 1
            if error is not None and self.error is None:
                self.error = error
                self.cv.notify_all()
            elif self.pending and len(self.pending) == self.active and self.error is None:
                self._evaluate()


def run_ensemble(posterior: _Posterior, p0: np.ndarray, steps: int, *, thin_by: int = 1, seed: int = 0,
                 moves: Any = None, backend: str | os.PathLike[str] | None = None,
                 progress: bool = False) -> list[emcee.EnsembleSampler]:
    """Run one emcee sampler per frame of ``posterior`` from walkers ``p0`` (T, W, n), in lockstep.

    Every log-probability call of every sampler is batched into one evaluation of
    ``posterior.log_prob_numpy`` (see :class:`_Lockstep`; one frame needs no thread). ``backend``: an
    HDF5 file (groups ``frame_<t>``) written while running. Returns the samplers (``steps`` stored states
    each, every ``thin_by``-th move). Seeded: one random stream per frame from ``seed``.
    """
    T, W, n = p0.shape
    if W < 2 * n:
        raise ValueError(f"emcee's ensemble moves need at least 2 x {n} = {2 * n} walkers for {n} parameters, "
                         f"got {W}")
    if W % 2:
        raise ValueError(f"use an even number of walkers, got {W}")
    backends: list[Any] = [None] * T
    if backend is not None:
        _hdf5_available()
        backends = [_LockedHDFBackend(str(backend), name=f"frame_{t}") for t in range(T)]
    seeds = np.random.SeedSequence(seed).generate_state(T)
    bar = tqdm(total=steps * thin_by, desc="emcee", disable=not progress, leave=False)
    lock = None if T == 1 else _Lockstep(posterior, T)
    samplers = []
    for t in range(T):
        if lock is None:
            def fn(c: np.ndarray) -> np.ndarray:
                return posterior.log_prob_numpy(c, np.zeros(c.shape[0], dtype=np.int64))
        else:
            fn = lock.function(t)
        s = emcee.EnsembleSampler(W, n, fn, vectorize=True, moves=moves, backend=backends[t])
        s.random_state = np.random.RandomState(int(seeds[t])).get_state()
        samplers.append(s)

    def work(t: int) -> None:
        for _ in samplers[t].sample(p0[t], iterations=steps, thin_by=thin_by, store=True):
            if t == 0:
                bar.update(thin_by)

    if lock is None:
        work(0)
        bar.close()
        return samplers
    errors: list[BaseException | None] = [None] * T

    def thread(t: int) -> None:
        err = None
        try:
            work(t)
        except BaseException as e:  # noqa: BLE001 - re-raised below
            err = errors[t] = e
        lock.finish(err)

    threads = [threading.Thread(target=thread, args=(t,), daemon=True, name=f"emcee-frame-{t}") for t in range(T)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    bar.close()
    if lock.error is not None:
        raise lock.error
    for e in errors:
        if e is not None:
            raise e
    return samplers


def _hessian(fun, x: torch.Tensor, h: float = 1e-4) -> torch.Tensor:
    """``(T, n, n)`` Hessians of the independent rows of ``fun`` at ``x`` (T, n): central differences of
    the autograd gradient (2 n batched gradient evaluations), symmetrised."""
    T, n = x.shape

    def grad(xv: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            xv = xv.detach().requires_grad_(True)
            (g,) = torch.autograd.grad(fun(xv).sum(), xv)
        return g

    H = torch.zeros(T, n, n, dtype=_DT)
    for i in range(n):
        e = torch.zeros(n, dtype=_DT)
        e[i] = h
        H[:, :, i] = (grad(x + e) - grad(x - e)) / (2 * h)
    return 0.5 * (H + H.transpose(-1, -2))


def _laplace_covariance(H: torch.Tensor, max_std: np.ndarray) -> np.ndarray:
    """``(T, n, n)`` covariance from Hessians of the negative log posterior: eigenvalues made positive
    (``|lambda|``, at least ``1 / max(max_std)^2``: a flat or concave direction gets a bounded width), then
    each marginal capped at ``max_std``."""
    Hn = H.detach().cpu().numpy()
    T, n, _ = Hn.shape
    floor = 1.0 / float(np.max(max_std)) ** 2
    cov = np.empty_like(Hn)
    for t in range(T):
        if np.isfinite(Hn[t]).all():
            w, V = np.linalg.eigh(Hn[t])
        else:
            w, V = np.ones(n), np.eye(n)
        w = np.maximum(np.abs(np.nan_to_num(w, nan=floor)), floor)
        C = (V / w) @ V.T
        sd = np.sqrt(np.clip(np.diag(C), 1e-300, None))
        scale = np.minimum(1.0, max_std / sd)
        cov[t] = C * scale[:, None] * scale[None, :]
    return cov


def _refine_and_laplace(posterior: _Posterior, x0: np.ndarray, iters: int, max_std: np.ndarray,
                        laplace: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Mode (T, n) and Laplace covariance (T, n, n) of the posterior, from ``x0``.

    The mode is found by :func:`hgplvm.optim.batched_lbfgs` in coordinates whitened by the Laplace
    covariance at ``x0`` (so that latents, radians and metres are on one footing); the covariance is the
    Laplace approximation at the mode.
    """
    from hgplvm.optim import batched_lbfgs

    T, n = x0.shape
    frames_all = torch.arange(T)

    def fun(x: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        return -posterior.log_prob(x, frames_all if rows is None else frames_all[rows])

    x = torch.as_tensor(x0, dtype=_DT)
    if iters > 0:
        L = torch.as_tensor(np.linalg.cholesky(_laplace_covariance(_hessian(fun, x), max_std)
                                               + 1e-15 * np.eye(n)), dtype=_DT)  # (T, n, n)

        def fun_u(u: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            return fun(x[rows] + (L[rows] @ u[..., None])[..., 0], rows)

        u, _, _ = batched_lbfgs(fun_u, torch.zeros(T, n, dtype=_DT), max_iter=iters, history=10, tol=1e-10)
        with torch.no_grad():
            x_new = x + (L @ u.detach()[..., None])[..., 0]
            f_new, f_old = fun(x_new), fun(x)
        x = torch.where((torch.isfinite(f_new) & (f_new <= f_old))[:, None], x_new, x)
    if not laplace:
        return x.numpy(), None
    return x.numpy(), _laplace_covariance(_hessian(fun, x), max_std)


def _initial_walkers(posterior: _Posterior, mode: np.ndarray, cov: np.ndarray, walkers: int, scale: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Walkers ``(T, W, n)`` drawn from ``N(mode, scale^2 cov)``; a draw far below the mode's density (by
    more than ``max(25, 2 n)`` nats, where a Gaussian posterior has next to no mass) moves halfway to the
    mode until it is not (an ensemble cannot pull a stranded walker back)."""
    T, n = mode.shape
    p0 = np.empty((T, walkers, n))
    for t in range(T):
        L = np.linalg.cholesky(cov[t] + 1e-15 * np.eye(n))
        p0[t] = mode[t] + scale * rng.standard_normal((walkers, n)) @ L.T
    frames = np.repeat(np.arange(T), walkers)
    lp_mode = posterior.log_prob_numpy(mode, np.arange(T))
    gap = max(25.0, 2.0 * n)
    for _ in range(40):
        lp = posterior.log_prob_numpy(p0.reshape(-1, n), frames).reshape(T, walkers)
        bad = ~np.isfinite(lp) | (lp < lp_mode[:, None] - gap)
        if not bad.any():
            break
        p0[bad] = 0.5 * (p0[bad] + np.broadcast_to(mode[:, None], p0.shape)[bad])
    else:
        raise RuntimeError("could not place the walkers where the posterior is positive")
    return p0


def _autocorr(chain: np.ndarray) -> tuple[np.ndarray, bool]:
    """emcee's integrated autocorrelation time of a stored chain (S, W, n) and its reliability."""
    log = logging.getLogger("emcee.autocorr")
    level = log.level
    log.setLevel(logging.ERROR)  # quiet=True still logs "chain is shorter than 50 tau": we flag it instead
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tau = emcee.autocorr.integrated_time(chain, quiet=True)
    finally:
        log.setLevel(level)
    tau = np.where(np.isfinite(tau), tau, float(chain.shape[0]))
    return tau, bool(chain.shape[0] > 50 * np.max(tau))


def _collect(samplers: list[emcee.EnsembleSampler], burn: int, kind: str, names: Sequence[str],
             start: np.ndarray, info: dict[str, Any]) -> PosteriorSamples:
    chain = np.stack([s.get_chain() for s in samplers])  # (T, S, W, n)
    log_prob = np.stack([s.get_log_prob() for s in samplers])
    S = chain.shape[1]
    if not 0 <= burn < S:
        raise ValueError(f"burn must be in [0, {S}) stored steps, got {burn}")
    acc = np.stack([s.acceptance_fraction for s in samplers])
    taus, rel = zip(*(_autocorr(chain[t, burn:]) for t in range(chain.shape[0])), strict=True)
    return PosteriorSamples(kind, tuple(names), chain, log_prob, burn, start, acc, np.stack(taus),
                            np.array(rel), info=info)


def _thinned(res: PosteriorSamples, max_samples: int, rng: np.random.Generator) -> np.ndarray:
    """``(T, M, n)`` post-burn samples thinned by half the median autocorrelation time, at most ``max_samples``."""
    T = res.num_frames
    out = []
    M = None
    for t in range(T):
        step = max(1, int(0.5 * np.median(res.autocorr_time[t])))
        s = res.chain[t, res.burn::step].reshape(-1, res.num_parameters)
        out.append(s)
        M = s.shape[0] if M is None else min(M, s.shape[0])
    M = min(int(M or 0), max_samples)
    return np.stack([s[np.sort(rng.choice(s.shape[0], size=M, replace=False))] for s in out])


def _default_burn(steps: int, burn: int | None) -> int:
    if burn is None:
        return steps // 4
    if not 0 <= burn < steps:
        raise ValueError(f"burn must be in [0, steps = {steps}), got {burn}")
    return int(burn)


def _check_run(walkers: int, steps: int, thin_by: int) -> None:
    if steps < 2:
        raise ValueError(f"steps must be at least 2, got {steps}")
    if walkers < 2:
        raise ValueError(f"walkers must be at least 2, got {walkers}")
    if thin_by < 1:
        raise ValueError(f"thin_by must be >= 1, got {thin_by}")


def _finish_backend(backend: Any) -> Path | None:
    if backend is None:
        return None
    p = Path(backend)
    return p.with_name(p.name + ".partial")


# ================================================================================================ public API
def sample_pose_posterior(
    model: Any,
    joints: Any,
    confidence: Any = None,
    *,
    fit: Any = None,
    sigma: Any = (0.02, 0.02, 0.04),
    noise: str = "gaussian",
    df: float = 4.0,
    weights: Any = "confidence",
    free: str = "all",
    rotation: str = "yaw",
    tree_variance: str = "exact",
    model_error: Any = "none",
    shape: bool = False,
    skeleton: Any = None,
    up: Any = (0.0, 1.0, 0.0),
    walkers: int | None = None,
    steps: int = 2000,
    burn: int | None = None,
    thin_by: int = 1,
    moves: Any = None,
    refine_iter: int = 50,
    init_scale: float = 1.0,
    max_joint_samples: int = 2000,
    backend: str | os.PathLike[str] | None = None,
    seed: int = 0,
    progress: bool = False,
    fit_options: Mapping[str, Any] | None = None,
) -> PosteriorSamples:
    """Posterior samples of the pose of fitted frames (see the module docstring).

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
        :func:`estimators.fitting.fit_to_joints` (``loss="squared"``, this ``sigma``, ``free``, ``rotation``,
        ``estimate_shape=shape``, plus ``fit_options``).
    sigma : float or (3,)
        Noise scale per camera axis, metres (default 20 mm on x and y, 40 mm on depth).
    noise, df
        ``"gaussian"`` or ``"student_t"`` (per-joint 3-D t with ``df`` degrees of freedom).
    weights
        ``"confidence"`` (default), ``"fit"`` (``W1 * W2 * confidence``) or a ``(T, P)`` array.
    free : {"all", "root"}
        Sample every node's latent (the tree as the prior) or the root's only.
    rotation : {"yaw", "full", "fixed"}
        Sampled rotation about ``up``, any rotation, or the rigid transform held at the fit.
    tree_variance : {"exact", "map"}
        ``free="all"``: internal nodes' predictive variances at the samples, or held at the MAP.
    model_error : {"none", "gp"} or ModelError
        ``"none"``: the decoded pose is the pose. Otherwise a covariance of the prior's error in the points
        is added to the noise of the visible joints and gives the true joints a conditional Gaussian around
        the decoded pose (see :meth:`PosePosterior.linearise`): ``"gp"`` the leaves' predictive variance
        of the features, linearised at the mode; a :class:`ModelError` an empirical covariance of the
        prior's error on clips it never saw, measured leave-clips-out on the training clips
        (:func:`leave_clips_out_model_error`, the default way; the bench and ``hgplvm sample
        --model-error-folds`` use it). A frame with one whole occlusion group unseen uses that group's
        measured covariance (:attr:`ModelError.hidden`).
    shape
        Also sample the dog shape coefficients (the fit estimates them: ``estimate_shape=True``).
    walkers
        Ensemble size (even, at least twice the number of parameters); default ``max(32, 2 n + 2)``.
    steps, burn, thin_by
        Stored steps per walker (``thin_by`` moves each), stored steps discarded (default ``steps // 4``).
    moves
        emcee moves (default the stretch move).
    refine_iter
        L-BFGS iterations on this posterior from the fit before sampling (0: start at the fit).
    init_scale
        Walkers start from ``N(mode, init_scale^2 * Laplace covariance)``.
    max_joint_samples
        Joint positions are computed for at most this many post-burn samples per frame (thinned by half
        the median autocorrelation time).
    backend
        Path of an HDF5 file for emcee's backend (needs h5py); written as ``<path>.partial`` while
        running and renamed when done.
    seed
        Seeds the walkers' start and every sampler (one stream per frame).

    Returns
    -------
    PosteriorSamples
        ``kind="pose"``, with the joints' posterior.
    """
    from .dog import DogModel
    from .fitting import fit_to_joints
    from .weights import fitting_weights

    t_start = time.perf_counter()
    if backend is not None:
        _hdf5_available()
    if not isinstance(model, DogModel):
        model = DogModel.load(model)
    X = np.array(joints, dtype=np.float64)
    if X.ndim == 2:
        X = X[None]
    sk0 = model.skeleton if skeleton is None else skeleton
    J, E = sk0.num_joints, sk0.num_end_sites
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[1] not in (J, J + E):
        raise ValueError(f"joints must be (T, P, 3) with P = {J} (joints) or {J + E} (joints then end sites), "
                         f"got {X.shape}")
    T, P = X.shape[:2]
    _check_run(walkers or 2, steps, thin_by)
    C = np.ones((T, P)) if confidence is None else np.array(confidence, dtype=np.float64).reshape(T, P)
    missing = ~np.isfinite(X).all(-1)
    C = np.where(missing, 0.0, C)
    sk = model.skeleton if skeleton is None else skeleton
    if fit is None:
        fo = {"free": free, "loss": "squared", "sigma": tuple(np.broadcast_to(np.asarray(sigma, float), (3,))),
              "rotation": "yaw" if rotation == "fixed" else rotation, "estimate_shape": shape,
              "up": tuple(float(v) for v in np.asarray(up, float).reshape(3))}
        fo.update(fit_options or {})
        fit = fit_to_joints(model, X, C, skeleton=skeleton, progress=progress, **fo)
    if fit.joints.shape[0] != T:
        raise ValueError(f"the fit has {fit.joints.shape[0]} frames, the joints {T}")
    if isinstance(weights, str):
        if weights == "confidence":
            W = C
        elif weights == "fit":
            W = fitting_weights(X, fit.skeleton, C)
        else:
            raise ValueError(f"weights must be 'confidence', 'fit' or a (T, P) array, got {weights!r}")
    else:
        W = np.asarray(weights, dtype=np.float64)
        if W.shape != (T, P):
            raise ValueError(f"weights must have shape {(T, P)}, got {W.shape}")
        W = np.where(missing, 0.0, W)
    if not shape and skeleton is None:
        sk = fit.skeleton  # the fit's skeleton (the shape model's, when the fit estimated it)
    shape_model = None
    if shape:
        if fit.shape_coefficients is None:
            raise ValueError("shape=True needs a fit with shape coefficients (fit_to_joints(estimate_shape=True))")
        from skeleton.shape import ShapeModel

        shape_model = getattr(model, "shape_model", None) or ShapeModel.default_dog(sk)
    post = PosePosterior(model, X, W, fit.latents, fit.rotation, fit.translation, sigma=sigma, noise=noise,
                         df=df, free=free, rotation_mode=rotation, tree_variance=tree_variance, skeleton=sk,
                         shape_model=shape_model, shape_coefficients=fit.shape_coefficients, up=up,
                         model_error=model_error)
    n = post.ndim
    max_std = np.concatenate([np.full(post.nlat, 1.0), np.full(post.nrot, 0.5), np.full(post.ntr, 0.5),
                              np.full(post.nshape, 1.0)])
    x0 = post.start()
    if not (isinstance(model_error, str) and model_error == "none"):  # linearise at the mode without it
        x0, _ = _refine_and_laplace(post, x0, refine_iter, max_std, laplace=False)
        post.linearise(x0)
    W_ = walkers if walkers is not None else max(32, 2 * n + 2)
    info = {"sigma": post.sigma.tolist(), "noise": noise, "df": df if noise == "student_t" else None,
            "free": free, "rotation": rotation, "tree_variance": tree_variance if free == "all" else None,
            "shape": shape, "weights": weights if isinstance(weights, str) else "array", "model_error": model_error if isinstance(model_error, str) else "empirical",
            "fit_objective": np.asarray(fit.objective).tolist(), "fit_seconds": float(fit.seconds)}
    res = _run(post, x0, W_, steps, burn, thin_by, moves, refine_iter, init_scale, backend, seed,
               progress, "pose", info, max_std)
    rng = np.random.default_rng(seed + 1)
    sub = _thinned(res, max_joint_samples, rng)
    Tm, M = sub.shape[:2]
    frames = np.repeat(np.arange(Tm), M)
    with torch.no_grad():
        flat = sub.reshape(-1, n)
        pts = torch.cat([post.true_points(flat[i:i + 8192], frames[i:i + 8192], rng)
                         for i in range(0, flat.shape[0], 8192)])
    js = pts.numpy().reshape(Tm, M, P, 3)
    mean = js.mean(1)
    d = js - mean[:, None]
    cov = np.einsum("tmpi,tmpj->tpij", d, d) / max(1, M - 1)
    res.joint_samples, res.joint_mean, res.joint_cov = js, mean, cov
    res.info["seconds"] = time.perf_counter() - t_start
    res.info["joint_samples"] = M
    res.info["flagged_frames"] = np.flatnonzero(np.asarray(fit.flagged)).tolist()
    return res


def _run(post: _Posterior, x0: np.ndarray, walkers: int, steps: int, burn: int | None, thin_by: int, moves: Any,
         refine_iter: int, init_scale: float, backend: Any, seed: int, progress: bool, kind: str,
         info: dict[str, Any], max_std: np.ndarray) -> PosteriorSamples:
    _check_run(walkers, steps, thin_by)
    b = _default_burn(steps, burn)
    if not init_scale > 0:
        raise ValueError(f"init_scale must be positive, got {init_scale}")
    t0 = time.perf_counter()
    mode, cov = _refine_and_laplace(post, x0, refine_iter, max_std)
    assert cov is not None
    rng = np.random.default_rng(seed)
    p0 = _initial_walkers(post, mode, cov, walkers, init_scale, rng)
    t1 = time.perf_counter()
    partial = _finish_backend(backend)
    if partial is not None:
        _hdf5_available()
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.unlink(missing_ok=True)
    c1 = time.process_time()
    samplers = run_ensemble(post, p0, steps, thin_by=thin_by, seed=seed, moves=moves, backend=partial,
                            progress=progress)
    t2 = time.perf_counter()
    c2 = time.process_time()
    info = {**info, "walkers": walkers, "steps": steps, "thin_by": thin_by, "burn": b,
            "refine_init_seconds": t1 - t0, "sampling_seconds": t2 - t1,
            "seconds_per_1000_steps": (t2 - t1) / (steps * thin_by) * 1000.0,
            "sampling_cpu_seconds": c2 - c1, "cpu_seconds_per_1000_steps": (c2 - c1) / (steps * thin_by) * 1000.0,
            "frames": post.num_frames, "torch_threads": torch.get_num_threads(),
            "backend": None if backend is None else str(backend)}
    res = _collect(samplers, b, kind, post.names, mode, info)
    if partial is not None:
        os.replace(partial, Path(backend))
    return res


def sample_latent_posterior(
    model: Any,
    Y: Any,
    mask: Any = None,
    *,
    free: str = "all",
    root: str | None = None,
    start: Mapping[str, Any] | None = None,
    walkers: int | None = None,
    steps: int = 2000,
    burn: int | None = None,
    thin_by: int = 1,
    moves: Any = None,
    refine_iter: int = 50,
    init_scale: float = 1.0,
    max_feature_samples: int = 2000,
    backend: str | os.PathLike[str] | None = None,
    seed: int = 0,
    progress: bool = False,
) -> PosteriorSamples:
    """Posterior samples of the latents of new feature rows ``Y`` (T, D) (see the module docstring).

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
    walkers, steps, burn, thin_by, moves, refine_iter, init_scale, backend, seed, progress
        As :func:`sample_pose_posterior`.
    max_feature_samples
        Decoded features are computed for at most this many post-burn samples per row.

    Returns
    -------
    PosteriorSamples
        ``kind="latent"`` with ``feature_mean`` and ``feature_var``.
    """
    t_start = time.perf_counter()
    if backend is not None:
        _hdf5_available()
    post = LatentPosterior(model, Y, mask, free=free, root=root)
    prior = post.prior
    if start is None:
        Yv = torch.where(post.mask, post.Yn * prior.Y_scale + prior.Y_mean, torch.zeros_like(post.Yn))
        proj = prior.project(Yv, post.mask, root=post.root, free=free)
        start = proj.latents
    T = post.num_frames
    x0 = np.concatenate([np.asarray(start[n], dtype=np.float64).reshape(T, -1) for n in post.dims], 1)
    n = post.ndim
    W_ = walkers if walkers is not None else max(32, 2 * n + 2)
    info = {"free": free, "root": post.root, "observed_columns": post.mask.sum(1).tolist()}
    res = _run(post, x0, W_, steps, burn, thin_by, moves, refine_iter, init_scale, backend, seed, progress,
               "latent", info, np.full(n, 1.0))
    rng = np.random.default_rng(seed + 1)
    sub = _thinned(res, max_feature_samples, rng)
    Tm, M = sub.shape[:2]
    mean, var = post.features(sub.reshape(-1, n))
    mean = mean.numpy().reshape(Tm, M, -1)
    var = var.numpy().reshape(Tm, M, -1)
    res.feature_mean = mean.mean(1)
    res.feature_var = mean.var(1) + var.mean(1)
    res.info["seconds"] = time.perf_counter() - t_start
    res.info["feature_samples"] = M
    return res
