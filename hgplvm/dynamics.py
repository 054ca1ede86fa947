"""GP dynamics on latents (GPDM; Wang, Fleet & Hertzmann, PAMI 2008), time-step aware.

Within every training sequence, consecutive frames ``i -> j`` (time step ``dt = t_j - t_i > 0``) of a node's
latents follow

    (x_j - x_i) / dt = f(z_i) + e,    e ~ N(0, noise / dt),    f ~ GP(0, k_rbf + k_linear)

with ``z_i = x_i`` (first order) or ``z_i = [x_i, (x_i - x_h) / dt_h]`` (second order: the previous
velocity enters too; ``h`` the frame before ``i``). Every latent dimension is an independent output of one
GP, so the dynamics term is, exactly as a node's likelihood, one dense Cholesky factor over the M pairs::

    log p(X) = sum_d log N(V[:, d] | 0, K(Z, Z) + diag(noise / dt))  -  q * sum_pairs log dt

(the last term is the Jacobian of ``x_j -> (x_j - x_i) / dt``, so the value is a density over the latents
whatever the steps). With a constant step this is Wang et al.'s GPDM with the mean function ``x_i`` (the
kernel models the change); the step enters so that frames subsampled from a clip keep their real time
step, and a model learnt at one frame rate predicts at another (an Euler step of the learnt velocity field;
the noise grows with the step, as a Brownian motion's). No pair crosses a sequence boundary: frames of
different sequences never pair up. Frames of one sequence are ordered by their time stamps (or, without
time stamps, by row, one unit apart).

The term is added to :meth:`hgplvm.HGPLVM.log_prior` (a product with the node's other priors), times
``weight`` (Wang et al.'s "balanced" GPDM raises it to D/q).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan

from .linalg import cholesky, gaussian_log_density
from .node import make_kernel

__all__ = ["GPDynamics", "DynamicsPosterior", "dynamics_config", "DYNAMICS_KEYS"]

#: Keys of the ``dynamics`` model option (a JSON-able mapping, saved with the model).
DYNAMICS_KEYS = ("nodes", "order", "weight", "noise_floor")


def dynamics_config(value: Any, roots: tuple[str, ...], names: tuple[str, ...]) -> dict[str, Any] | None:
    """Normalise the ``dynamics`` model option.

    ``None``/``False``: no dynamics. ``True`` or ``"root"``: first-order dynamics on every root. A node
    name or a list of names: first order on those. A mapping with keys :data:`DYNAMICS_KEYS`:
    ``nodes`` (names; default the roots), ``order`` (1 or 2), ``weight`` (> 0, default 1),
    ``noise_floor`` (default 1e-6).
    """
    if value is None or value is False:
        return None
    if value is True or value == "root":
        value = {}
    elif isinstance(value, str):
        value = {"nodes": [value]}
    elif isinstance(value, (list, tuple)):
        value = {"nodes": list(value)}
    if not isinstance(value, Mapping):
        raise ValueError(f"dynamics must be None, True, a node name, a list of names or a mapping, got {value!r}")
    unknown = set(value) - set(DYNAMICS_KEYS)
    if unknown:
        raise ValueError(f"dynamics: unknown keys {sorted(unknown)}; allowed: {list(DYNAMICS_KEYS)}")
    nodes = value.get("nodes") or list(roots)
    if isinstance(nodes, str):
        nodes = [nodes]
    for n in nodes:
        if n not in names:
            raise ValueError(f"dynamics: no node named {n!r}; nodes: {list(names)}")
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"dynamics: a node is listed twice in {list(nodes)}")
    order = value.get("order", 1)
    if order not in (1, 2) or isinstance(order, bool):
        raise ValueError(f"dynamics: order must be 1 or 2, got {order!r}")
    weight = value.get("weight", 1.0)
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight > 0:
        raise ValueError(f"dynamics: weight must be a positive number, got {weight!r}")
    floor = value.get("noise_floor", 1e-6)
    if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not floor > 0:
        raise ValueError(f"dynamics: noise_floor must be a positive number, got {floor!r}")
    return {"nodes": list(nodes), "order": int(order), "weight": float(weight), "noise_floor": float(floor)}


def _pairs(times: np.ndarray, sequences: np.ndarray, order: int, where: str
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index arrays (prev2, prev, cur) of the dynamics pairs, every one inside one sequence.

    ``prev2`` is -1 for first order. Frames of a sequence are ordered by time; equal time stamps in one
    sequence, or a sequence shorter than ``order + 1`` frames, raise ``ValueError``.
    """
    if not np.isfinite(times).all():
        bad = int(np.flatnonzero(~np.isfinite(times))[0])
        raise ValueError(f"{where}: time stamp of frame {bad} is {times[bad]} (dynamics need finite times)")
    prev2: list[np.ndarray] = []
    prev: list[np.ndarray] = []
    cur: list[np.ndarray] = []
    for s in np.unique(sequences):
        rows = np.flatnonzero(sequences == s)
        rows = rows[np.argsort(times[rows], kind="stable")]
        if rows.size < order + 1:
            raise ValueError(
                f"{where}: sequence {int(s)} has {rows.size} frame(s); order-{order} dynamics need at least "
                f"{order + 1} frames per sequence (drop it, or merge it into another sequence)")
        dt = np.diff(times[rows])
        if (dt <= 0).any():
            k = int(np.flatnonzero(dt <= 0)[0])
            raise ValueError(f"{where}: sequence {int(s)} has two frames (rows {rows[k]} and {rows[k + 1]}) "
                             f"at the same time {times[rows[k]]}")
        cur.append(rows[order:])
        prev.append(rows[order - 1:-1])
        prev2.append(rows[:-2] if order == 2 else np.full(rows.size - 1, -1))
    return np.concatenate(prev2), np.concatenate(prev), np.concatenate(cur)


@dataclass(frozen=True)
class DynamicsPosterior:
    """Cached factor of a trained dynamics GP: inputs ``Z`` (M, d_in), ``L`` = chol(K + D) (M, M),
    ``alpha`` = (K + D)^-1 V (M, q)."""

    Z: torch.Tensor
    L: torch.Tensor
    alpha: torch.Tensor


class GPDynamics(gpytorch.Module):
    """Time-step-aware GP dynamics of one node's latents (see the module docstring).

    Parameters
    ----------
    node : str
        The node whose latents follow the dynamics.
    latent_dim : int
        q.
    times : array (n,)
        Time stamps of the node's training rows (any unit; the pairs' steps are their differences).
    sequences : array (n,) of int
        Sequence id of every row; no pair crosses a sequence.
    order : {1, 2}
    weight : float
        Multiplies the log density.
    """

    # buffers (not saved: derived from the model's times and sequences), registered in __init__
    prev2: torch.Tensor
    prev: torch.Tensor
    cur: torch.Tensor
    dt: torch.Tensor
    dt_prev: torch.Tensor

    def __init__(self, node: str, latent_dim: int, times: Any, sequences: Any, *, order: int = 1,
                 weight: float = 1.0, noise_floor: float = 1e-6, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        self.node = node
        self.latent_dim = latent_dim
        self.order = order
        self.weight = weight
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        s = np.asarray(sequences).reshape(-1)
        if t.shape != s.shape:
            raise ValueError(f"dynamics of node {node!r}: {t.size} time stamps for {s.size} sequence ids")
        # the pairs are derived from the model's times and sequences (saved there), not saved again
        p2, p1, c = _pairs(t, s, order, f"dynamics of node {node!r}")
        self.register_buffer("prev2", torch.as_tensor(p2, device=device), persistent=False)
        self.register_buffer("prev", torch.as_tensor(p1, device=device), persistent=False)
        self.register_buffer("cur", torch.as_tensor(c, device=device), persistent=False)
        self.register_buffer("dt", torch.as_tensor(t[c] - t[p1], dtype=dtype, device=device), persistent=False)
        dtp = t[p1] - t[np.maximum(p2, 0)] if order == 2 else np.ones_like(p1, dtype=np.float64)
        self.register_buffer("dt_prev", torch.as_tensor(dtp, dtype=dtype, device=device), persistent=False)
        self.kernel = make_kernel("rbf+linear", order * latent_dim).to(dtype=dtype, device=device)
        self.register_parameter("raw_noise", torch.nn.Parameter(torch.zeros((), dtype=dtype, device=device)))
        self.register_constraint("raw_noise", GreaterThan(noise_floor))

    @property
    def num_pairs(self) -> int:
        return int(self.cur.shape[0])

    @property
    def step(self) -> float:
        """The median time step of the training pairs (the default step of :meth:`simulate`)."""
        return float(self.dt.median())

    @property
    def noise(self) -> torch.Tensor:
        """Noise variance of the velocity per unit time (the step's noise is ``noise / dt``)."""
        return self.raw_noise_constraint.transform(self.raw_noise)

    @noise.setter
    def noise(self, value: float) -> None:
        v = torch.as_tensor(value, dtype=self.raw_noise.dtype, device=self.raw_noise.device)
        with torch.no_grad():
            self.raw_noise.copy_(self.raw_noise_constraint.inverse_transform(v))

    # ------------------------------------------------------------------ pairs
    def inputs_outputs(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """GP inputs ``Z`` (M, order q) and outputs ``V`` (M, q, velocities) of the training pairs of ``X`` (n, q)."""
        xp = X[self.prev]
        V = (X[self.cur] - xp) / self.dt[:, None]
        if self.order == 1:
            return xp, V
        vp = (xp - X[self.prev2]) / self.dt_prev[:, None]
        return torch.cat([xp, vp], dim=-1), V

    @torch.no_grad()
    def initialise(self, X: torch.Tensor) -> None:
        """Hyperparameters from the pairs of the initial latents ``X`` (n, q)."""
        Z, V = self.inputs_outputs(X)
        var = float(V.pow(2).mean().clamp_min(1e-12))
        rbf, lin = self.kernel.kernels
        rbf.outputscale = var
        rbf.base_kernel.lengthscale = torch.ones_like(rbf.base_kernel.lengthscale)
        lin.variance = torch.full_like(lin.variance, 0.1 * var / float(Z.pow(2).mean().clamp_min(1e-12)))
        self.noise = max(0.1 * var * float(self.dt.median()), 2 * self.raw_noise_constraint.lower_bound.item())

    def covariance(self, Z: torch.Tensor) -> torch.Tensor:
        """``K(Z, Z) + diag(noise / dt)`` (M, M)."""
        K = self.kernel(Z, Z).to_dense()
        return K + torch.diag(self.noise / self.dt)

    def log_density(self, X: torch.Tensor) -> torch.Tensor:
        """``weight * log p(X)`` (a scalar, total over pairs) of the node's training latents ``X`` (n, q)."""
        Z, V = self.inputs_outputs(X)
        q = V.shape[1]
        value = gaussian_log_density(self.covariance(Z), V, where=f"dynamics of node {self.node!r}")
        return self.weight * (value - q * torch.log(self.dt).sum())

    def log_hyperprior(self) -> torch.Tensor:
        total = torch.zeros((), dtype=self.dt.dtype, device=self.dt.device)
        for _, module, prior, closure, _ in self.kernel.named_priors():
            total = total + prior.log_prob(closure(module)).sum()
        return total

    # ------------------------------------------------------------------ prediction
    def posterior(self, X: torch.Tensor) -> DynamicsPosterior:
        """Cholesky factor and weights at the training latents ``X`` (n, q), without gradients."""
        with torch.no_grad():
            Z, V = self.inputs_outputs(X.detach())
            L, _ = cholesky(self.covariance(Z), where=f"dynamics of node {self.node!r}")
            alpha = torch.cholesky_solve(V, L)
        return DynamicsPosterior(Z, L, alpha)

    def predict(self, post: DynamicsPosterior, z: torch.Tensor, *, with_var: bool = True
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Velocity mean (..., q) and the GP's variance (...,) (without the step noise) at inputs ``z``
        (..., order q); differentiable in ``z``."""
        batch = z.shape[:-1]
        zf = z.reshape(-1, z.shape[-1])
        Ks = self.kernel(zf, post.Z).to_dense()
        mean = (Ks @ post.alpha).reshape(*batch, -1)
        if not with_var:
            return mean, None
        kss = self.kernel(zf, diag=True)
        w = torch.linalg.solve_triangular(post.L, Ks.T, upper=False)
        var = (kss - w.pow(2).sum(0)).clamp_min(1e-12).reshape(batch)
        return mean, var

    def trajectory_log_density(self, post: DynamicsPosterior, x: torch.Tensor, dt: torch.Tensor | float,
                               *, with_var: bool = True) -> torch.Tensor:
        """Log density of new trajectories ``x`` (..., T, q) under the learnt dynamics, one term per step
        (each step's predictive given the training pairs, the steps' GP values taken as independent, as in
        GPDM tracking), summed over steps: a tensor (...,). ``dt``: scalar or (T - 1,) steps; the first
        ``order`` frames contribute no term."""
        T = x.shape[-2]
        if T < self.order + 1:
            return torch.zeros(x.shape[:-2], dtype=x.dtype, device=x.device)
        dt_t = torch.as_tensor(dt, dtype=x.dtype, device=x.device)
        dt_t = dt_t.expand(T - 1) if dt_t.ndim == 0 else dt_t
        if dt_t.shape[-1] != T - 1:
            raise ValueError(f"dt must be a scalar or have {T - 1} steps, got shape {tuple(dt_t.shape)}")
        xp = x[..., self.order - 1:-1, :]
        d = dt_t[self.order - 1:]
        if self.order == 1:
            z = xp
        else:
            z = torch.cat([xp, (xp - x[..., :-2, :]) / dt_t[:-1, None]], dim=-1)
        v = (x[..., self.order:, :] - xp) / d[:, None]
        mean, var = self.predict(post, z, with_var=with_var)
        s2 = self.noise.detach() / d if var is None else var + self.noise.detach() / d
        q = x.shape[-1]
        r2 = (v - mean).pow(2).sum(-1)
        lp = -0.5 * (r2 / s2 + q * torch.log(2 * math.pi * s2)) - q * torch.log(d)
        return lp.sum(-1)

    @torch.no_grad()
    def simulate(self, post: DynamicsPosterior, x0: torch.Tensor, steps: int, *, dt: float | None = None,
                 sample: bool = False, samples: int = 1, generator: torch.Generator | None = None
                 ) -> torch.Tensor:
        """Roll the dynamics forward from ``x0`` ((q,) or, second order, (2, q): the last two latents).

        Returns (steps + 1, q) (the mean path: each step the mean velocity) or, with ``sample=True``,
        (samples, steps + 1, q) sampled paths (each step a draw from the predictive, conditional on the
        training pairs). The first row is ``x0``'s last latent.
        """
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        h = self.step if dt is None else float(dt)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"dt must be a positive number, got {dt!r}")
        q = self.latent_dim
        x0 = torch.as_tensor(x0, dtype=self.dt.dtype, device=self.dt.device)
        need = (self.order, q) if self.order == 2 else (q,)
        if x0.shape != need and not (self.order == 1 and x0.shape == (1, q)):
            raise ValueError(f"x0 must have shape {need} for order-{self.order} dynamics of node "
                             f"{self.node!r}, got {tuple(x0.shape)}")
        if not torch.isfinite(x0).all():
            raise ValueError("x0 contains NaN or inf")
        S = samples if sample else 1
        hist = x0.reshape(-1, q)[None].expand(S, -1, q)
        prev2 = hist[:, 0]  # the step before (order 2; unused by order 1)
        prev = hist[:, -1]
        out = [prev]
        for _ in range(steps):
            z = prev if self.order == 1 else torch.cat([prev, (prev - prev2) / h], dim=-1)
            mean, var = self.predict(post, z, with_var=sample)
            v = mean
            if sample:
                assert var is not None  # predict(with_var=True) returns it
                sd = (var + self.noise / h).sqrt()[:, None]
                e = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device="cpu").to(mean.device)
                v = mean + sd * e
            prev2, prev = prev, prev + h * v
            out.append(prev)
        path = torch.stack(out, dim=1)
        return path if sample else path[0]

    def extra_repr(self) -> str:
        return f"node={self.node!r}, order={self.order}, pairs={self.num_pairs}, weight={self.weight:g}"
