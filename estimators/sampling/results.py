"""What the samplers return: :class:`PosteriorSamples` (chains, diagnostics, joint or feature posteriors)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from .._files import jsonable, savez_atomic

__all__ = ["PosteriorSamples", "credible_radius"]


def credible_radius(level: float, dof: int = 3) -> float:
    """Mahalanobis radius of the central ``level`` credible ellipsoid of a ``dof``-dimensional Gaussian."""
    if not 0 < level < 1:
        raise ValueError(f"credible level must be in (0, 1), got {level}")
    return float(math.sqrt(stats.chi2.ppf(level, dof)))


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

    def _joint_cov(self) -> np.ndarray:
        self._need_joints()
        assert self.joint_cov is not None
        return self.joint_cov

    @property
    def joint_std(self) -> np.ndarray:
        """``(T, P, 3)`` posterior standard deviation of every joint coordinate (m)."""
        cov = self._joint_cov()
        return np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0.0, None))

    @property
    def joint_spread(self) -> np.ndarray:
        """``(T, P)`` RMS radius of every joint's posterior cloud, ``sqrt(trace(cov))`` (m)."""
        cov = self._joint_cov()
        return np.sqrt(np.clip(np.trace(cov, axis1=-2, axis2=-1), 0.0, None))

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
            "info": np.array(json.dumps(jsonable(self.info))),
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

