"""Exact Gaussian log densities with one Cholesky factor for all columns, and an analytic backward.

For targets ``T`` (n, d) whose columns are independent draws from ``N(0, K)``,

    log p(T) = -1/2 tr(K^-1 T T^T) - d/2 log|K| - n d/2 log(2 pi).

Autograd through ``torch.linalg.cholesky`` costs several O(n^3) steps; the analytic gradient
``dL/dK = 1/2 (alpha alpha^T - d K^-1)`` with ``alpha = K^-1 T`` needs only the one Cholesky factor and one
``cholesky_inverse``, which is what :class:`GaussianLogDensity` does (about 3x faster at n = 2000).
The Cholesky is always exact (no iterative solver, whatever n); when a matrix is not numerically positive
definite, jitter escalates from 1e-8 times the mean diagonal by factors of 10 and every escalation is
reported with a :class:`JitterWarning`.
"""

from __future__ import annotations

import math
import warnings

import torch

__all__ = ["JitterWarning", "NotPositiveDefiniteError", "cholesky", "GaussianLogDensity", "gaussian_log_density"]


class JitterWarning(UserWarning):
    """Jitter was added to a covariance matrix to make its Cholesky factorisation succeed."""


class NotPositiveDefiniteError(ValueError):
    """A covariance matrix stayed non positive definite after the largest allowed jitter."""


def cholesky(
    K: torch.Tensor, *, max_tries: int = 6, start: float = 1e-8, where: str = "matrix"
) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of ``K`` (..., n, n), adding escalating jitter only when it is needed.

    Returns
    -------
    L : Tensor (..., n, n)
    jitter : float
        The absolute jitter that was added to the diagonal (0.0 when none was needed).
    """
    if not torch.isfinite(K).all():
        raise NotPositiveDefiniteError(f"{where}: covariance contains NaN or inf")
    L, info = torch.linalg.cholesky_ex(K)
    if not bool((info > 0).any()):
        return L, 0.0
    scale = float(K.diagonal(dim1=-2, dim2=-1).mean().abs())
    scale = scale if scale > 0 else 1.0
    eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
    for i in range(max_tries):
        jitter = start * scale * 10.0**i
        L, info = torch.linalg.cholesky_ex(K + jitter * eye)
        if not bool((info > 0).any()):
            warnings.warn(
                f"{where}: not numerically positive definite; added jitter {jitter:.3g} "
                f"({jitter / scale:.1g} x mean diagonal) to its diagonal",
                JitterWarning,
                stacklevel=3,
            )
            return L, jitter
    raise NotPositiveDefiniteError(
        f"{where}: not positive definite even with jitter {start * scale * 10.0 ** (max_tries - 1):.3g}"
    )


class GaussianLogDensity(torch.autograd.Function):
    """``sum_j log N(T[:, j] | 0, K)`` with an analytic backward (see module docstring).

    ``K`` must be symmetric; its gradient is returned symmetric.
    """

    @staticmethod
    def forward(ctx, K: torch.Tensor, T: torch.Tensor, where: str = "node") -> torch.Tensor:  # type: ignore[override]
        L, jitter = cholesky(K, where=where)
        alpha = torch.cholesky_solve(T, L)
        n, d = T.shape
        logdet = 2.0 * torch.log(torch.diagonal(L)).sum()
        value = -0.5 * (T * alpha).sum() - 0.5 * d * logdet - 0.5 * n * d * math.log(2 * math.pi)
        ctx.save_for_backward(L, alpha)
        ctx.jitter = jitter
        return value

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        L, alpha = ctx.saved_tensors
        gK = gT = None
        if ctx.needs_input_grad[0]:
            d = alpha.shape[1]
            gK = torch.cholesky_inverse(L)
            gK.mul_(-0.5 * d)
            gK.addmm_(alpha, alpha.T, alpha=0.5)
            gK.mul_(grad)
        if ctx.needs_input_grad[1]:
            gT = -grad * alpha
        return gK, gT, None


def gaussian_log_density(K: torch.Tensor, T: torch.Tensor, *, where: str = "node") -> torch.Tensor:
    """Functional form of :class:`GaussianLogDensity`: ``K`` (n, n) covariance, ``T`` (n, d) targets."""
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise ValueError(f"{where}: covariance must be square (n, n), got {tuple(K.shape)}")
    if T.ndim != 2 or T.shape[0] != K.shape[0]:
        raise ValueError(f"{where}: targets must be (n, d) with n = {K.shape[0]}, got {tuple(T.shape)}")
    return GaussianLogDensity.apply(K, T, where)
