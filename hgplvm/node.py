"""A latent node: latent positions ``X`` (n, q) as a parameter, a gpytorch kernel and a positive noise.

The node's GP maps its latent space to its targets (a leaf's data columns, or its children's latents);
every target column is an independent draw from ``N(0, K(X, X) + noise I)``. One Cholesky factor serves all
columns (:mod:`hgplvm.linalg`).

Scale of non-root latents
-------------------------
Under joint MAP a child's latents can shrink together with its parent's signal and noise variances, which
makes the objective unbounded (pitfall 3 of the reference implementation). A non-root node therefore stores
a raw parameter ``Z`` and uses ``X = (Z - mean(Z)) / std(Z)`` (per dimension, over its training rows): its
latents have zero mean and unit variance by construction, so neither the parent's targets nor the node's own
lengthscales can trade scale away. The root is pinned by its prior and uses ``X = Z``. See
``bench/bench_degeneracies.py`` for the measurement that chose this remedy.
"""

from __future__ import annotations

import math
from typing import Any, Literal, overload

import gpytorch
import torch
from gpytorch.constraints import GreaterThan, Interval, Positive
from gpytorch.kernels import LinearKernel, MaternKernel, RBFKernel, ScaleKernel

from .linalg import cholesky, gaussian_log_density, rbf_gaussian_log_density

__all__ = ["LatentNode", "NodePosterior", "make_kernel", "make_prior"]


def make_prior(cfg: dict[str, Any] | None) -> gpytorch.priors.Prior | None:
    """A gpytorch prior from JSON-able config: ``{"type": "gamma", "concentration": a, "rate": b}`` or
    ``{"type": "lognormal", "loc": m, "scale": s}``; None gives None."""
    if cfg is None:
        return None
    kind = cfg.get("type")
    if kind == "gamma":
        return gpytorch.priors.GammaPrior(float(cfg["concentration"]), float(cfg["rate"]))
    if kind == "lognormal":
        return gpytorch.priors.LogNormalPrior(float(cfg["loc"]), float(cfg["scale"]))
    raise ValueError(f"unknown prior config {cfg!r}; use type 'gamma' or 'lognormal'")


def _lengthscale_constraint(floor: float | None, ceiling: float | None) -> Interval | Positive:
    if floor is None or floor <= 0:
        return Positive()
    if ceiling is not None:
        return Interval(floor, ceiling)
    return GreaterThan(floor)


def make_kernel(
    kind: str,
    q: int,
    *,
    lengthscale_floor: float | None = None,
    lengthscale_prior: dict[str, Any] | None = None,
) -> gpytorch.kernels.Kernel:
    """The kernel named in a :class:`~hgplvm.spec.NodeSpec`, with ARD over the q latent dimensions."""
    constraint = _lengthscale_constraint(lengthscale_floor, None)
    if kind == "rbf":
        base = RBFKernel(ard_num_dims=q, lengthscale_constraint=constraint,
                         lengthscale_prior=make_prior(lengthscale_prior))
        return ScaleKernel(base)
    if kind == "matern52":
        base = MaternKernel(nu=2.5, ard_num_dims=q, lengthscale_constraint=constraint,
                            lengthscale_prior=make_prior(lengthscale_prior))
        return ScaleKernel(base)
    if kind == "linear":
        return LinearKernel(ard_num_dims=q)
    if kind == "rbf+linear":
        base = RBFKernel(ard_num_dims=q, lengthscale_constraint=constraint,
                         lengthscale_prior=make_prior(lengthscale_prior))
        return ScaleKernel(base) + LinearKernel(ard_num_dims=q)
    raise ValueError(f"unknown kernel {kind!r}")


class NodePosterior:
    """Cached quantities of a trained node: ``L`` = chol(K + noise I) (n, n), ``alpha`` = (K + noise I)^-1 T,
    ``Kinv`` = (K + noise I)^-1 (for predictive variances by one matrix product).

    ``Kinv`` is computed from ``L`` on first use unless given: the predictive means need only ``alpha``, and the
    inverse is half of a 2000-frame model's set-up (nine nodes: ~2 s of ~4.5 s on one core), which the encoder's
    fit and every decode without variances never use.
    """

    __slots__ = ("X", "L", "alpha", "_Kinv")

    def __init__(self, X: torch.Tensor, L: torch.Tensor, alpha: torch.Tensor, Kinv: torch.Tensor | None = None):
        self.X, self.L, self.alpha, self._Kinv = X, L, alpha, Kinv

    @property
    def Kinv(self) -> torch.Tensor:
        if self._Kinv is None:
            with torch.no_grad():
                self._Kinv = torch.cholesky_inverse(self.L)
        return self._Kinv

    def __repr__(self) -> str:
        return f"NodePosterior(n={self.L.shape[-1]}, q={self.X.shape[-1]}, d={self.alpha.shape[-1]})"


class LatentNode(gpytorch.Module):
    """One node of an H-GPLVM.

    Parameters
    ----------
    name : str
    num_rows : int
        Training frames n of this node.
    latent_dim : int
        q.
    kernel : str
        Kernel name, see :func:`make_kernel`.
    standardise : bool
        Use ``X = standardise(Z)`` (non-root nodes); see the module docstring.
    noise : float or None
        Fixed noise variance; None learns it, constrained to exceed ``noise_floor``.
    """

    def __init__(
        self,
        name: str,
        num_rows: int,
        latent_dim: int,
        *,
        kernel: str = "rbf",
        standardise: bool = False,
        noise: float | None = None,
        noise_floor: float = 1e-6,
        lengthscale_floor: float | None = None,
        lengthscale_prior: dict[str, Any] | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.name = name
        self.latent_dim = latent_dim
        self.standardise = standardise
        self.kernel_name = kernel
        self.Z = torch.nn.Parameter(torch.zeros(num_rows, latent_dim, dtype=dtype, device=device))
        self.kernel = make_kernel(kernel, latent_dim, lengthscale_floor=lengthscale_floor,
                                  lengthscale_prior=lengthscale_prior).to(dtype=dtype, device=device)
        self.fixed_noise = noise
        if noise is None:
            self.register_parameter("raw_noise", torch.nn.Parameter(torch.zeros((), dtype=dtype, device=device)))
            self.register_constraint("raw_noise", GreaterThan(noise_floor))
        else:
            self.register_buffer("fixed_noise_value", torch.tensor(float(noise), dtype=dtype, device=device))

    # ------------------------------------------------------------------ parameters
    @property
    def noise(self) -> torch.Tensor:
        if self.fixed_noise is not None:
            return self.fixed_noise_value
        return self.raw_noise_constraint.transform(self.raw_noise)

    @noise.setter
    def noise(self, value: float) -> None:
        if self.fixed_noise is not None:
            raise ValueError(f"node {self.name!r}: noise is fixed at {self.fixed_noise}")
        v = torch.as_tensor(value, dtype=self.raw_noise.dtype, device=self.raw_noise.device)
        with torch.no_grad():
            self.raw_noise.copy_(self.raw_noise_constraint.inverse_transform(v))

    @property
    def X(self) -> torch.Tensor:
        """Effective latent positions (n, q) used by the GP and by the parent's targets."""
        return self.latent_transform(self.Z)

    def latent_transform(self, Z: torch.Tensor) -> torch.Tensor:
        if not self.standardise:
            return Z
        mu = Z.mean(0, keepdim=True)
        sd = Z.var(0, unbiased=False, keepdim=True).clamp_min(1e-12).sqrt()
        return (Z - mu) / sd

    def set_latents(self, X: torch.Tensor) -> None:
        """Set ``Z`` so that :attr:`X` equals ``X`` (after standardisation for non-root nodes)."""
        with torch.no_grad():
            X = torch.as_tensor(X, dtype=self.Z.dtype, device=self.Z.device)
            if X.shape != self.Z.shape:
                raise ValueError(f"node {self.name!r}: latents must be {tuple(self.Z.shape)}, got {tuple(X.shape)}")
            self.Z.copy_(self.latent_transform(X) if self.standardise else X)

    @property
    def lengthscale(self) -> torch.Tensor:
        """ARD lengthscales (q,), or ones for a kernel without lengthscales."""
        k = self.kernel
        if isinstance(k, gpytorch.kernels.AdditiveKernel):
            k = k.kernels[0]
        base = getattr(k, "base_kernel", k)
        ls = getattr(base, "lengthscale", None)
        if ls is None:
            return torch.ones(self.latent_dim, dtype=self.Z.dtype, device=self.Z.device)
        return ls.reshape(-1)

    @property
    def outputscale(self) -> torch.Tensor:
        k = self.kernel
        if isinstance(k, gpytorch.kernels.AdditiveKernel):
            k = k.kernels[0]
        return getattr(k, "outputscale", torch.ones((), dtype=self.Z.dtype, device=self.Z.device))

    def hyperparameters(self) -> dict[str, torch.Tensor]:
        """Constrained hyperparameter values by name (read access)."""
        out = {"noise": self.noise.detach()}
        for name, _, closure_value in self._constrained():
            out[name] = closure_value.detach()
        return out

    def _constrained(self):
        for pname, _ in self.kernel.named_parameters():
            mod_path, _, raw = pname.rpartition(".")
            mod = self.kernel
            for part in filter(None, mod_path.split(".")):
                mod = getattr(mod, part) if not part.isdigit() else mod[int(part)]
            clean = raw[4:] if raw.startswith("raw_") else raw
            yield (f"{mod_path}.{clean}" if mod_path else clean), mod, getattr(mod, clean)

    # ------------------------------------------------------------------ densities
    def covariance(self, X: torch.Tensor | None = None) -> torch.Tensor:
        """``K(X, X) + noise I`` (n, n), dense."""
        X = self.X if X is None else X
        K = self.kernel(X, X).to_dense()
        return K + self.noise * torch.eye(K.shape[0], dtype=K.dtype, device=K.device)

    def log_density(self, T: torch.Tensor) -> torch.Tensor:
        """``sum_j log N(T[:, j] | 0, K + noise I)`` (total, a scalar) for targets ``T`` (n, d).

        The default kernel (``"rbf"``) takes the fused path :func:`~hgplvm.linalg.rbf_gaussian_log_density`
        (same value, about half the time); other kernels go through gpytorch and
        :func:`~hgplvm.linalg.gaussian_log_density`.
        """
        where = f"node {self.name!r}"
        k = self.kernel
        if self.kernel_name == "rbf" and isinstance(k, ScaleKernel) and type(k.base_kernel) is RBFKernel:
            return rbf_gaussian_log_density(self.X, k.base_kernel.lengthscale, k.outputscale, self.noise, T,
                                            where=where)
        return gaussian_log_density(self.covariance(), T, where=where)

    def log_hyperprior(self) -> torch.Tensor:
        """Sum of log densities of the kernel's hyperpriors (0 when none)."""
        total = torch.zeros((), dtype=self.Z.dtype, device=self.Z.device)
        for _, module, prior, closure, _ in self.kernel.named_priors():
            total = total + prior.log_prob(closure(module)).sum()
        return total

    def posterior(self, T: torch.Tensor) -> NodePosterior:
        """Cholesky factor and ``alpha`` for predictions, computed without gradients."""
        with torch.no_grad():
            X = self.X.detach()
            L, _ = cholesky(self.covariance(X), where=f"node {self.name!r}")
            alpha = torch.cholesky_solve(T.detach(), L)
        return NodePosterior(X, L, alpha)

    @overload
    def predict(self, post: NodePosterior, x: torch.Tensor, *, with_var: Literal[True] = ...,
                include_noise: bool = ...) -> tuple[torch.Tensor, torch.Tensor]: ...

    @overload
    def predict(self, post: NodePosterior, x: torch.Tensor, *, with_var: Literal[False],
                include_noise: bool = ...) -> tuple[torch.Tensor, None]: ...

    @overload
    def predict(self, post: NodePosterior, x: torch.Tensor, *, with_var: bool,
                include_noise: bool = ...) -> tuple[torch.Tensor, torch.Tensor | None]: ...

    def predict(
        self, post: NodePosterior, x: torch.Tensor, *, with_var: bool = True, include_noise: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Posterior mean (..., d) and variance (...,) at latent points ``x`` (..., q); differentiable in x.

        The variance is shared by all target columns of a node (one kernel per node).
        """
        batch = x.shape[:-1]
        xf = x.reshape(-1, x.shape[-1])
        Ks = self.kernel(xf, post.X).to_dense()  # (B, n)
        mean = Ks @ post.alpha
        var = None
        if with_var:
            kss = self.kernel(xf, diag=True)
            var = (kss - ((Ks @ post.Kinv) * Ks).sum(-1)).clamp_min(1e-12)
            if include_noise:
                var = var + self.noise.detach()
            var = var.reshape(batch)
        return mean.reshape(*batch, -1), var

    def training_variance(self, post: NodePosterior, *, include_noise: bool = True) -> torch.Tensor:
        """The predictive variance (n,) at this node's own training latents ``post.X``, as :meth:`predict` gives it,
        in closed form: with ``K' = K + s I = L L^T``, ``k_i^T K'^-1 k_i = k_ii - s + s^2 (K'^-1)_ii``, so the
        variance without noise is ``s - s^2 (K'^-1)_ii`` (``s`` read off ``L``, so a Cholesky jitter is included):
        ``O(n)`` after the inverse instead of an ``(n, n) x (n, n)`` product (~1.5 s at n = 2000 on one core).
        No gradient. :class:`~hgplvm.sparse.SparseLatentNode` predicts instead (its ``post.X`` are inducing
        inputs)."""
        with torch.no_grad():
            kss = self.kernel(post.X, diag=True)
            s = (post.L * post.L).sum(-1) - kss
            var = (s - s * s * torch.diagonal(post.Kinv)).clamp_min(1e-12)
            return var + self.noise.detach() if include_noise else var

    def predictive_log_density(
        self, post: NodePosterior, x: torch.Tensor, t: torch.Tensor, mask: torch.Tensor | None = None,
        *, missing: str = "marginal",
    ) -> torch.Tensor:
        """``log N(t | mean(x), var(x) + noise)`` summed over target columns; (...,) for x (..., q), t (..., d).

        ``mask`` (..., d) of booleans selects observed columns. ``missing``: ``"marginal"`` (default) the
        other columns contribute nothing (they are integrated out); ``"mode"`` each unobserved column
        contributes its density at its own predictive mean, ``-(log var + log 2 pi) / 2``: the maximum over
        the missing values, so that maximising over ``x`` is joint MAP over latents and missing columns.
        """
        if missing not in ("marginal", "mode"):
            raise ValueError(f"missing must be 'marginal' or 'mode', got {missing!r}")
        mean, var = self.predict(post, x, include_noise=True)
        assert var is not None
        r2 = (t - mean) ** 2
        if mask is not None:
            r2 = torch.where(mask, r2, torch.zeros_like(r2))
            count = mask.to(r2.dtype).sum(-1) if missing == "marginal" else torch.full(
                r2.shape[:-1], float(r2.shape[-1]), dtype=r2.dtype, device=r2.device)
        else:
            count = torch.full(r2.shape[:-1], float(r2.shape[-1]), dtype=r2.dtype, device=r2.device)
        return -0.5 * (r2.sum(-1) / var + count * (torch.log(var) + math.log(2 * math.pi)))

    def extra_repr(self) -> str:
        return f"name={self.name!r}, n={self.Z.shape[0]}, q={self.latent_dim}, kernel={self.kernel_name!r}"
