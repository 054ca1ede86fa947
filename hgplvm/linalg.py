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

__all__ = [
    "JitterWarning",
    "NotPositiveDefiniteError",
    "cholesky",
    "GaussianLogDensity",
    "gaussian_log_density",
    "RBFGaussianLogDensity",
    "rbf_gaussian_log_density",
]


class JitterWarning(UserWarning):
    """Jitter was added to a covariance matrix to make its Cholesky factorisation succeed."""


class NotPositiveDefiniteError(ValueError):
    """A covariance matrix stayed non positive definite after the largest allowed jitter."""


#: Smallest n for which the CPU paths go through scipy's LAPACK (below it torch's own routines are as fast and
#: skip the thread-limit context).
LAPACK_MIN_SIZE = 400
_controller = None


def _lapack():
    """scipy's LAPACK wrappers and a context that holds scipy's BLAS to torch's thread count.

    Without it OpenBLAS runs on every core whatever ``torch.set_num_threads`` says, and on a busy machine its
    spinning threads can make a small factorisation hundreds of times slower (bench/RESULTS.md, "hgplvm:
    objective + gradient"; ``bench/bench_linalg.py``).
    """
    global _controller
    from scipy.linalg import lapack

    if _controller is None:
        from threadpoolctl import ThreadpoolController

        _controller = ThreadpoolController()
    return lapack, _controller.limit(limits=torch.get_num_threads(), user_api="blas")


def _lapack_ok(A: torch.Tensor) -> bool:
    return (
        A.ndim == 2
        and A.shape[0] >= LAPACK_MIN_SIZE
        and A.device.type == "cpu"
        and A.dtype in (torch.float64, torch.float32)
    )


def _use_lapack(K: torch.Tensor) -> bool:
    """Whether :func:`cholesky` factors ``K`` through scipy's LAPACK: one large CPU matrix, no autograd.

    scipy's OpenBLAS ``potrf`` on the row-major matrix read as the column-major upper factor was faster than
    torch's Cholesky on the x86 CPUs measured (bench/RESULTS.md, "hgplvm: objective + gradient";
    ``bench/bench_linalg.py``).
    """
    return _lapack_ok(K) and not (torch.is_grad_enabled() and K.requires_grad)


def _torch_cholesky(K: torch.Tensor) -> tuple[torch.Tensor, bool]:
    L, info = torch.linalg.cholesky_ex(K)
    return L, not bool((info > 0).any())


def _lapack_cholesky(K: torch.Tensor) -> tuple[torch.Tensor, bool]:
    lapack, threads = _lapack()
    potrf = lapack.dpotrf if K.dtype == torch.float64 else lapack.spotrf
    # the row-major lower triangle of K is the column-major upper triangle of K^T = K: factor that as
    # U^T U (U upper, column-major), whose transpose L = U^T comes back row-major without a copy
    with threads:
        c, info = potrf(K.detach().contiguous().numpy().T, lower=0, clean=1)
    return torch.from_numpy(c.T), info == 0


def cholesky(
    K: torch.Tensor, *, max_tries: int = 6, start: float = 1e-8, where: str = "matrix", check_finite: bool = True
) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of ``K`` (..., n, n), adding escalating jitter only when it is needed.

    Returns
    -------
    L : Tensor (..., n, n)
    jitter : float
        The absolute jitter that was added to the diagonal (0.0 when none was needed).
    """
    if check_finite and not torch.isfinite(K).all():
        raise NotPositiveDefiniteError(f"{where}: covariance contains NaN or inf")
    factor = _lapack_cholesky if _use_lapack(K) else _torch_cholesky
    L, ok = factor(K)
    if ok:
        return L, 0.0
    scale = float(K.diagonal(dim1=-2, dim2=-1).mean().abs())
    scale = scale if scale > 0 else 1.0
    eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
    for i in range(max_tries):
        jitter = start * scale * 10.0**i
        L, ok = factor(K + jitter * eye)
        if ok:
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


def _cholesky_solve(T: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """``(L L^T)^-1 T``: scipy's ``potrs`` on the CPU (reads the row-major ``L`` as its column-major transpose,
    no copy; torch's ``cholesky_solve`` copies ``L`` first), torch elsewhere."""
    if _lapack_ok(L) and L.is_contiguous():
        lapack, threads = _lapack()
        potrs = lapack.dpotrs if L.dtype == torch.float64 else lapack.spotrs
        with threads:
            x, info = potrs(L.detach().numpy().T, T.detach().numpy(), lower=0)
        if info == 0:
            return torch.from_numpy(x).to(T.dtype)
    return torch.cholesky_solve(T, L)


def _inverse_in_place(L: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """``(L L^T)^-1`` as a row-major (n, n) tensor, for the backward of :class:`RBFGaussianLogDensity`.

    On the CPU (n >= :data:`LAPACK_MIN_SIZE`), LAPACK's ``potri`` through scipy, written over ``L``'s own
    storage (the caller must not use ``L`` again) and only as the lower triangle, zeros above (second value
    True): as fast as torch's ``cholesky_inverse`` alone (``bench/bench_linalg.py``) but without a second
    (n, n) buffer or the mirroring. Elsewhere ``cholesky_inverse`` (the full symmetric matrix, second value
    False).
    """
    if _lapack_ok(L) and L.is_contiguous():
        lapack, threads = _lapack()
        potri = lapack.dpotri if L.dtype == torch.float64 else lapack.spotri
        # row-major lower L = column-major upper U: potri writes the column-major upper triangle of the
        # inverse in place, i.e. its row-major lower triangle (above it L's zeros stay)
        with threads:
            inv, info = potri(L.detach().numpy().T, lower=0, overwrite_c=1)
        if info != 0:  # cannot happen for a factor potrf accepted (a zero pivot); L is spoilt now
            raise NotPositiveDefiniteError(f"potri failed on a Cholesky factor (info {info})")
        # a new tensor over the same memory: its in-place updates leave L's version counter alone
        return torch.from_numpy(inv.T), True
    G = torch.cholesky_inverse(L)
    # symmetric and returned column-major: its transpose is the same matrix, row-major, which the elementwise
    # product with K and the product with u need (10x slower when strided)
    return (G.mT if not G.is_contiguous() and G.mT.is_contiguous() else G.contiguous()), False


class RBFGaussianLogDensity(torch.autograd.Function):
    """``sum_j log N(T[:, j] | 0, s exp(-|x_a - x_b|^2_l / 2) + noise I)`` fused with its analytic backward.

    The same density as :class:`GaussianLogDensity` of gpytorch's ``ScaleKernel(RBFKernel(ard))`` plus noise,
    for the default kernel of every exact node, but the covariance is built in place and the gradients with
    respect to the latents, lengthscales, outputscale and noise are formed from ``G = dL/dK`` directly:
    with ``W = G * K_f`` (elementwise, ``K_f`` the noise-free kernel matrix) and ``u = X / l``,

        dL/du_a = -2 (sum_b W_ab u_a - (W u)_a),   dL/ds = sum(W) / s,   dL/dnoise = tr(G).

    About 8 passes over the (n, n) matrix besides the Cholesky and the inverse, against ~40 through gpytorch's
    kernel under autograd: at n = 2000 this halves the time of an objective + gradient.
    """

    @staticmethod
    def forward(ctx, X, lengthscale, outputscale, noise, T, where="node"):  # type: ignore[override]
        u = X / lengthscale
        u = u - u.mean(0, keepdim=True)  # distances are shift invariant; centring keeps them accurate
        r = (u * u).sum(1, keepdim=True)
        one = torch.ones_like(r)
        log_s = torch.log(outputscale)
        # one product of augmented (n, q + 2) matrices gives log K_f = log s - |u_a - u_b|^2 / 2 in one pass:
        # [u, -r/2 + log s, 1] [u, 1, -r/2]^T; rounding can push it above log s, hence the clamp
        K = torch.cat([u, log_s - 0.5 * r, one], 1) @ torch.cat([u, one, -0.5 * r], 1).T
        K.clamp_max_(float(log_s)).exp_()
        K.diagonal().add_(noise)
        # finite inputs (checked by rbf_gaussian_log_density) give a finite K: exp of a non-positive number
        L, jitter = cholesky(K, where=where, check_finite=False)
        alpha = _cholesky_solve(T, L)
        n, d = T.shape
        logdet = 2.0 * torch.log(torch.diagonal(L)).sum()
        value = -0.5 * (T * alpha).sum() - 0.5 * d * logdet - 0.5 * n * d * math.log(2 * math.pi)
        ctx.save_for_backward(X, lengthscale, outputscale, noise, u, K, L, alpha)
        ctx.jitter = jitter
        return value

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        X, lengthscale, outputscale, noise, u, K, L, alpha = ctx.saved_tensors
        need_x, need_l, need_s, need_n, need_t = ctx.needs_input_grad[:5]
        gX = gl = gs = gn = gT = None
        if need_x or need_l or need_s or need_n:
            d = alpha.shape[1]
            # the first backward may overwrite the saved factor with the inverse; a second one (retain_graph)
            # factors K again
            if getattr(ctx, "consumed", False):
                L, _ = cholesky(K + ctx.jitter * torch.eye(K.shape[0], dtype=K.dtype, device=K.device),
                                where="backward", check_finite=False)
            G, tri = _inverse_in_place(L)
            ctx.consumed = tri  # the torch path leaves L intact
            G.addmm_(alpha, alpha.T, beta=-0.5 * d, alpha=0.5)  # G = dL/dK (its lower triangle if tri)
            if tri:
                G.tril_()
            gdiag = G.diagonal().clone()
            if need_n:
                gn = grad * gdiag.sum()
            W = G.mul_(K)  # G * (K_f + noise I) ...
            W.diagonal().sub_(gdiag * noise)  # ... = G * K_f
            if tri:  # W holds one triangle of the symmetric matrix: add its mirror image
                wdiag = W.diagonal()
                w = W.sum(1) + W.sum(0) - wdiag
                Wu = W @ u + (u.T @ W).T - wdiag.unsqueeze(1) * u
            else:
                w = W.sum(1)
                Wu = W @ u
            if need_s:
                gs = grad * w.sum() / outputscale
            if need_x or need_l:
                gu = -2.0 * grad * (w.unsqueeze(1) * u - Wu)
                # u was centred: the centring's gradient vanishes because sum_a gu_a = 0 (W symmetric)
                if need_x:
                    gX = gu / lengthscale
                if need_l:
                    gl = -(gu * u).sum(0) / lengthscale
        if need_t:
            gT = -grad * alpha
        return gX, gl, gs, gn, gT, None


def rbf_gaussian_log_density(
    X: torch.Tensor,
    lengthscale: torch.Tensor,
    outputscale: torch.Tensor,
    noise: torch.Tensor,
    T: torch.Tensor,
    *,
    where: str = "node",
) -> torch.Tensor:
    """Functional form of :class:`RBFGaussianLogDensity`: ``X`` (n, q) latents, ``lengthscale`` (q,) or (1, q),
    ``outputscale`` and ``noise`` scalars, ``T`` (n, d) targets."""
    if X.ndim != 2 or T.ndim != 2 or T.shape[0] != X.shape[0]:
        raise ValueError(f"{where}: latents (n, q) and targets (n, d) must share n, got {tuple(X.shape)}, "
                         f"{tuple(T.shape)}")
    for name, v in (("latents", X), ("lengthscale", lengthscale), ("outputscale", outputscale), ("noise", noise)):
        if not bool(torch.isfinite(v).all()):
            raise NotPositiveDefiniteError(f"{where}: {name} contains NaN or inf")
    return RBFGaussianLogDensity.apply(X, lengthscale.reshape(-1), outputscale.reshape(()), noise.reshape(()), T,
                                       where)
