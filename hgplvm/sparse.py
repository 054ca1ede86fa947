"""Sparse latent nodes: a GP through ``M`` learnable inducing inputs instead of all ``n`` training latents.

A :class:`SparseLatentNode` is a :class:`~hgplvm.node.LatentNode` (same latents, kernel, noise, standardisation,
state-dict layout plus one parameter ``inducing`` (M, q)) whose density of its targets ``T`` (n, d) is one of

``"vfe"`` (default; Titsias 2009, the collapsed variational free energy, a lower bound of the exact density)::

    sum_j log N(T[:, j] | 0, Q + s I) - d / (2 s) tr(K - Q),     Q = K_nm K_mm^-1 K_mn

``"dtc"`` (deterministic training conditional; Seeger et al. 2003): the first term alone;

``"fitc"`` (Snelson & Ghahramani 2006): ``sum_j log N(T[:, j] | 0, Q + diag(K - Q) + s I)``.

With the inducing inputs at the training latents (``M = n``) all three equal the exact density.

Cost and memory. Every quantity the density needs is a sum over training rows of small ``(M, M)`` and
``(M, d)`` statistics of ``V = L_m^-1 K_m,rows`` (``L_m`` the Cholesky factor of ``K_mm``), so rows are
processed in chunks of ``chunk_size``; under autograd each chunk is checkpointed (recomputed in the
backward pass), so memory is ``O(chunk_size M + M^2)`` per node whatever ``n``, and time ``O(n M^2)``.
The posterior is a :class:`~hgplvm.node.NodePosterior` whose ``X`` is the inducing inputs, ``alpha`` (M, d)
and ``Kinv`` the (M, M) matrix ``A = K_mm^-1 - Sigma`` with ``Sigma = (K_mm + K_mn Lambda^-1 K_nm)^-1``: the
inherited :meth:`~hgplvm.node.LatentNode.predict` then gives ``mean = k(x, Z_u) alpha`` (``O(M)`` per query)
and ``var = k(x, x) - k^T A k`` (``O(M^2)``), so decoding, projection and saving work unchanged.

Inducing inputs live in the node's effective latent space (``X``, standardised for non-root nodes). They are
set from the latents by k-means (a seeded subset of the rows when ``M = n``) whenever :meth:`set_latents`
is called (the model's PCA initialisation does), lazily on first use otherwise, and are trained with every
other parameter (also when the latents are held fixed).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch.utils.checkpoint import checkpoint

from .linalg import cholesky
from .node import LatentNode, NodePosterior

__all__ = ["SparseLatentNode", "SPARSE_METHODS", "kmeans"]

#: Sparse approximations a node may use.
SPARSE_METHODS = ("vfe", "dtc", "fitc")

#: Default relative jitter on ``K_mm`` (times its mean diagonal), by dtype.
_JITTER = {torch.float64: 1e-10, torch.float32: 1e-6}


def kmeans(X: torch.Tensor, k: int, *, iters: int = 15, seed: int = 0, chunk_size: int = 8192) -> torch.Tensor:
    """Centres ``(k, q)`` of ``X`` ``(n, q)`` by Lloyd's algorithm from a seeded random subset of the rows.

    With ``k >= n`` the rows themselves are returned (all of them, in a seeded order, then repeats never
    happen because ``k > n`` is refused). Empty clusters keep their previous centre. Runs on ``X``'s device.
    """
    n = X.shape[0]
    if k < 1 or k > n:
        raise ValueError(f"kmeans: need 1 <= k <= n = {n}, got k = {k}")
    gen = torch.Generator(device="cpu").manual_seed(seed)
    perm = torch.randperm(n, generator=gen)[:k].to(X.device)
    C = X[perm].clone()
    if k == n:
        return C
    for _ in range(iters):
        sums = torch.zeros_like(C)
        counts = torch.zeros(k, dtype=X.dtype, device=X.device)
        for s in range(0, n, chunk_size):
            xc = X[s:s + chunk_size]
            d = (xc**2).sum(1, keepdim=True) - 2 * xc @ C.T + (C**2).sum(1)
            lab = d.argmin(1)
            sums.index_add_(0, lab, xc)
            counts.index_add_(0, lab, torch.ones_like(lab, dtype=X.dtype))
        filled = counts > 0
        C = torch.where(filled[:, None], sums / counts.clamp_min(1)[:, None], C)
    return C


class SparseLatentNode(LatentNode):
    """A latent node with a sparse (inducing-point) GP; see the module docstring.

    Parameters
    ----------
    name, num_rows, latent_dim, **kwargs
        As :class:`~hgplvm.node.LatentNode`.
    num_inducing : int
        M, number of inducing inputs (1 <= M <= num_rows).
    method : {"vfe", "dtc", "fitc"}
        The sparse approximation.
    chunk_size : int, optional
        Training rows per chunk (memory ``O(chunk_size M)``). None: about ``2^21 / M`` rows, at least 1024.
    jitter : float, optional
        Jitter added to ``K_mm``'s diagonal, relative to its mean diagonal. None: 1e-10 (float64), 1e-6
        (float32). More is added, with a :class:`~hgplvm.linalg.JitterWarning`, only if the Cholesky fails.
    seed : int
        Seed of the k-means initialisation of the inducing inputs.
    """

    def __init__(
        self,
        name: str,
        num_rows: int,
        latent_dim: int,
        *,
        num_inducing: int,
        method: str = "vfe",
        chunk_size: int | None = None,
        jitter: float | None = None,
        seed: int = 0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, num_rows, latent_dim, **kwargs)
        if isinstance(num_inducing, bool) or not isinstance(num_inducing, int) or not 1 <= num_inducing <= num_rows:
            raise ValueError(f"node {name!r}: num_inducing must be an integer in [1, {num_rows}] "
                             f"(the node's training rows), got {num_inducing!r}")
        if method not in SPARSE_METHODS:
            raise ValueError(f"node {name!r}: unknown sparse method {method!r}; choose one of {SPARSE_METHODS}")
        if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
            raise ValueError(f"node {name!r}: chunk_size must be a positive integer or None, got {chunk_size!r}")
        if jitter is not None and not jitter >= 0:
            raise ValueError(f"node {name!r}: jitter must be >= 0, got {jitter!r}")
        self.num_inducing = num_inducing
        self.method = method
        self.chunk_size = chunk_size if chunk_size is not None else max(1024, 2**21 // num_inducing)
        self.jitter = _JITTER.get(self.Z.dtype, 1e-6) if jitter is None else float(jitter)
        self.seed = seed
        self.inducing = torch.nn.Parameter(torch.zeros(num_inducing, latent_dim, dtype=self.Z.dtype, device=self.Z.device))
        self._inducing_set = False

    # ------------------------------------------------------------------ inducing inputs
    def initialise_inducing(self, X: torch.Tensor | None = None, *, seed: int | None = None) -> None:
        """Set the inducing inputs to k-means centres of ``X`` (n, q) (default: the node's latents)."""
        with torch.no_grad():
            X = self.X.detach() if X is None else torch.as_tensor(X, dtype=self.Z.dtype, device=self.Z.device)
            if X.ndim != 2 or X.shape[1] != self.latent_dim:
                raise ValueError(f"node {self.name!r}: inducing initialisation needs (n, {self.latent_dim}) points, "
                                 f"got {tuple(X.shape)}")
            if X.shape[0] < self.num_inducing:
                raise ValueError(f"node {self.name!r}: {self.num_inducing} inducing inputs need at least as many "
                                 f"points, got {X.shape[0]}")
            self.inducing.copy_(kmeans(X, self.num_inducing, seed=self.seed if seed is None else seed))
        self._inducing_set = True

    def set_latents(self, X: torch.Tensor) -> None:
        """Set the latents (as :meth:`LatentNode.set_latents`) and re-initialise the inducing inputs from them."""
        super().set_latents(X)
        self.initialise_inducing()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[override]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if prefix + "inducing" in state_dict:
            self._inducing_set = True

    def _inducing(self) -> torch.Tensor:
        if not self._inducing_set:
            self.initialise_inducing()
        return self.inducing

    # ------------------------------------------------------------------ statistics
    def _chunk_stats(self, Xc: torch.Tensor, Tc: torch.Tensor, U: torch.Tensor, Lm: torch.Tensor,
                     noise: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Sums over the rows of one chunk: ``Phi = W W^T`` (M, M), ``psi = W Tw`` (M, d), ``sum Tw^2``,
        ``sum log lambda``, ``sum (k_ii - q_ii)``, with ``W = V Lambda^-1/2``, ``Tw = Lambda^-1/2 T``."""
        Kmc = self.kernel(U, Xc).to_dense()  # (M, c)
        kd = self.kernel(Xc, diag=True)  # (c,)
        V = torch.linalg.solve_triangular(Lm, Kmc, upper=False)  # (M, c)
        gap = (kd - V.pow(2).sum(0)).clamp_min(0.0)  # (c,) diag(K - Q)
        if self.method == "fitc":
            r = (noise + gap).rsqrt()
            W = V * r
            Tw = Tc * r[:, None]
            return W @ W.T, W @ Tw, Tw.pow(2).sum(), -2.0 * r.log().sum(), gap.sum()
        # one noise for all rows: scale the (M, M) and (M, d) products instead of the (M, c), (c, d) factors
        inv = 1.0 / noise
        return (V @ V.T) * inv, (V @ Tc) * inv, Tc.pow(2).sum() * inv, Xc.shape[0] * noise.log(), gap.sum()

    def _stats(self, X: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...]]:
        U = self._inducing()
        Kmm = self.kernel(U, U).to_dense()
        scale = Kmm.diagonal().mean().detach().abs().clamp_min(1e-300)
        Kmm = Kmm + (self.jitter * scale) * torch.eye(Kmm.shape[0], dtype=Kmm.dtype, device=Kmm.device)
        Lm, _ = cholesky(Kmm, where=f"node {self.name!r} (K_mm of its inducing inputs)")
        noise = self.noise
        n = X.shape[0]
        total: list[torch.Tensor] | None = None
        use_ckpt = torch.is_grad_enabled() and n > self.chunk_size
        for s in range(0, n, self.chunk_size):
            args = (X[s:s + self.chunk_size], T[s:s + self.chunk_size], U, Lm, noise)
            if use_ckpt:
                part = checkpoint(self._chunk_stats, *args, use_reentrant=False)
            else:
                part = self._chunk_stats(*args)
            total = list(part) if total is None else [a + b for a, b in zip(total, part, strict=True)]
        assert total is not None
        return U, Lm, tuple(total)

    def _check_targets(self, T: torch.Tensor) -> None:
        if T.ndim != 2 or T.shape[0] != self.Z.shape[0]:
            raise ValueError(f"node {self.name!r}: targets must be (n, d) with n = {self.Z.shape[0]}, "
                             f"got {tuple(T.shape)}")

    # ------------------------------------------------------------------ densities
    def log_density(self, T: torch.Tensor) -> torch.Tensor:
        """The sparse approximation of ``sum_j log N(T[:, j] | 0, K + noise I)`` (a total, a scalar)."""
        self._check_targets(T)
        n, d = T.shape
        _, _, (Phi, psi, tt, loglam, gap) = self._stats(self.X, T)
        M = Phi.shape[0]
        B = Phi + torch.eye(M, dtype=Phi.dtype, device=Phi.device)
        LB, _ = cholesky(B, where=f"node {self.name!r} (inducing-point system)")
        c = torch.linalg.solve_triangular(LB, psi, upper=False)
        value = (-0.5 * n * d * math.log(2 * math.pi) - 0.5 * d * loglam - d * torch.log(LB.diagonal()).sum()
                 - 0.5 * tt + 0.5 * c.pow(2).sum())
        if self.method == "vfe":
            value = value - 0.5 * d * gap / self.noise
        return value

    def posterior(self, T: torch.Tensor) -> NodePosterior:
        """Inducing inputs ``X`` (M, q), ``L`` = chol(K_mm), ``alpha`` (M, d) and ``Kinv`` = ``A`` (M, M)."""
        self._check_targets(T)
        with torch.no_grad():
            U, Lm, (Phi, psi, _, _, _) = self._stats(self.X.detach(), T.detach())
            M = Phi.shape[0]
            eye = torch.eye(M, dtype=Phi.dtype, device=Phi.device)
            LB, _ = cholesky(Phi + eye, where=f"node {self.name!r} (inducing-point system)")
            c = torch.linalg.solve_triangular(LB, psi, upper=False)
            alpha = torch.linalg.solve_triangular(Lm.T, torch.linalg.solve_triangular(LB.T, c, upper=True), upper=True)
            Lm_inv = torch.linalg.solve_triangular(Lm, eye, upper=False)
            A = Lm_inv.T @ (eye - torch.cholesky_inverse(LB)) @ Lm_inv
            A = 0.5 * (A + A.T)
        return NodePosterior(U.detach().clone(), Lm, alpha, A)

    def training_variance(self, post: NodePosterior, *, include_noise: bool = True) -> torch.Tensor:
        """The predictive variance (n,) at the node's training latents (``post.X`` are the inducing inputs here,
        so no closed form: :meth:`predict` in batches)."""
        with torch.no_grad():
            X = self.X.detach()
            return torch.cat([self.predict(post, X[i:i + 512], with_var=True, include_noise=include_noise)[1]
                              for i in range(0, X.shape[0], 512)])

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, inducing={self.num_inducing}, method={self.method!r}"
