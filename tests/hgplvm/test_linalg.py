from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg
import torch

from hgplvm.linalg import JitterWarning, NotPositiveDefiniteError, cholesky, gaussian_log_density


def _direct(K: np.ndarray, T: np.ndarray) -> float:
    n, d = T.shape
    c, low = scipy.linalg.cho_factor(K, lower=True)
    alpha = scipy.linalg.cho_solve((c, low), T)
    logdet = 2 * np.log(np.diag(c)).sum()
    return float(-0.5 * np.sum(T * alpha) - 0.5 * d * logdet - 0.5 * n * d * np.log(2 * np.pi))


def _rbf(X, ls=0.7, var=1.3, noise=0.05):
    d2 = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    return var * np.exp(-0.5 * d2 / ls**2) + noise * np.eye(X.shape[0])


def test_exact_at_n1500_against_scipy():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((1500, 2))
    T = rng.standard_normal((1500, 7))
    K = _rbf(X)
    ours = float(gaussian_log_density(torch.tensor(K), torch.tensor(T)))
    ref = _direct(K, T)
    assert abs(ours - ref) <= 1e-8 * abs(ref)


def test_model_node_density_exact_at_n1500():
    from hgplvm import HGPLVM, TreeSpec

    rng = np.random.default_rng(1)
    Y = rng.standard_normal((1500, 5))
    model = HGPLVM(TreeSpec.flat(5, 2), Y, scaling="none")
    node = model.nodes["root"]
    X = node.X.detach().numpy()
    hp = node.hyperparameters()
    ls = hp["base_kernel.lengthscale"].numpy().reshape(-1)
    d2 = (((X[:, None, :] - X[None, :, :]) / ls) ** 2).sum(-1)
    K = float(hp["outputscale"]) * np.exp(-0.5 * d2) + float(hp["noise"]) * np.eye(1500)
    Yc = Y - Y.mean(0)
    ours = float(node.log_density(model.Yn))
    ref = _direct(K, Yc)
    assert abs(ours - ref) <= 1e-8 * abs(ref)


def test_analytic_backward_matches_autograd():
    rng = np.random.default_rng(2)
    X = torch.tensor(rng.standard_normal((40, 2)), requires_grad=True)
    T = torch.tensor(rng.standard_normal((40, 3)), requires_grad=True)

    def K_of(X):
        d2 = torch.cdist(X, X) ** 2
        return 1.1 * torch.exp(-0.5 * d2) + 0.1 * torch.eye(40, dtype=X.dtype)

    gaussian_log_density(K_of(X), T).backward()
    g_ours = X.grad.clone(), T.grad.clone()
    X.grad = T.grad = None
    K = K_of(X)
    dist = torch.distributions.MultivariateNormal(torch.zeros(40, dtype=X.dtype), covariance_matrix=K)
    dist.log_prob(T.T).sum().backward()
    assert torch.allclose(g_ours[0], X.grad, rtol=1e-8, atol=1e-10)
    assert torch.allclose(g_ours[1], T.grad, rtol=1e-8, atol=1e-10)


def test_jitter_escalates_and_is_reported():
    v = torch.ones(30, 1, dtype=torch.float64)
    K = v @ v.T  # rank one: not positive definite
    with pytest.warns(JitterWarning, match="added jitter"):
        L, jitter = cholesky(K)
    assert jitter > 0
    assert torch.allclose(L @ L.T, K + jitter * torch.eye(30, dtype=K.dtype))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, j0 = cholesky(K + torch.eye(30, dtype=K.dtype))
    assert j0 == 0.0


def test_non_finite_or_hopeless_matrix_is_an_error():
    K = torch.eye(4, dtype=torch.float64)
    K[0, 0] = float("nan")
    with pytest.raises(NotPositiveDefiniteError, match="NaN"):
        cholesky(K)
    with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
        cholesky(-torch.eye(4, dtype=torch.float64), max_tries=3)


def _fused_args(n=35, q=3, d=4, seed=3, dtype=torch.float64):
    rng = np.random.default_rng(seed)
    X = torch.tensor(rng.standard_normal((n, q)) + 5.0, dtype=dtype)  # offset: the centring must be exact
    T = torch.tensor(rng.standard_normal((n, d)), dtype=dtype)
    ls = torch.tensor(rng.uniform(0.5, 2.0, q), dtype=dtype)
    return [X, ls, torch.tensor(1.4, dtype=dtype), torch.tensor(0.07, dtype=dtype), T]


def _generic(X, ls, s, noise, T):
    from gpytorch.kernels import RBFKernel, ScaleKernel

    k = ScaleKernel(RBFKernel(ard_num_dims=X.shape[1])).to(X.dtype)
    u = X / ls  # the same kernel with the lengthscale folded into the inputs, so gradients reach ls
    k.base_kernel.lengthscale = 1.0
    k.outputscale = 1.0
    K = s * k(u, u).to_dense() + noise * torch.eye(X.shape[0], dtype=X.dtype)
    return gaussian_log_density(K, T)


@pytest.mark.parametrize("lapack", [True, False])
def test_fused_rbf_density_equals_gpytorch_kernel_path(lapack, monkeypatch):
    import hgplvm.linalg as hl

    # small matrices go through torch's routines (the path a CUDA device takes), large CPU ones through
    # scipy's LAPACK: move the threshold so that both run at this size
    monkeypatch.setattr(hl, "LAPACK_MIN_SIZE", 1 if lapack else 10**9)
    a = [t.clone().requires_grad_() for t in _fused_args()]
    b = [t.clone().requires_grad_() for t in _fused_args()]
    va = hl.rbf_gaussian_log_density(*a)
    vb = _generic(*b)
    va.backward()
    vb.backward()
    assert abs(float(va) - float(vb)) <= 1e-12 * abs(float(vb))
    for name, x, y in zip(("X", "lengthscale", "outputscale", "noise", "T"), a, b, strict=True):
        assert torch.allclose(x.grad, y.grad, rtol=1e-9, atol=1e-11), name


def test_fused_rbf_density_gradcheck_and_second_backward(monkeypatch):
    import hgplvm.linalg as hl
    from hgplvm.linalg import rbf_gaussian_log_density

    monkeypatch.setattr(hl, "LAPACK_MIN_SIZE", 1)  # the LAPACK path, which reuses the factor's memory

    args = [t.clone().requires_grad_() for t in _fused_args(n=12, q=2, d=3)]
    assert torch.autograd.gradcheck(rbf_gaussian_log_density, args)
    # the first backward reuses the saved factor's memory; a retained graph's second backward must agree
    v = rbf_gaussian_log_density(*args)
    v.backward(retain_graph=True)
    first = [t.grad.clone() for t in args]
    for t in args:
        t.grad = None
    v.backward()
    for g, t in zip(first, args, strict=True):
        assert torch.allclose(g, t.grad, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("lapack", [True, False])
def test_fused_rbf_density_float32_and_jitter(lapack, monkeypatch):
    import hgplvm.linalg as hl
    from hgplvm.linalg import rbf_gaussian_log_density

    monkeypatch.setattr(hl, "LAPACK_MIN_SIZE", 1 if lapack else 10**9)

    X, ls, s, noise, T = _fused_args(dtype=torch.float32)
    v64 = rbf_gaussian_log_density(*[t.double() for t in (X, ls, s, noise, T)])
    v32 = rbf_gaussian_log_density(X, ls, s, noise, T)
    assert v32.dtype == torch.float32 and abs(float(v32) - float(v64)) <= 1e-4 * abs(float(v64))
    # repeated latents and no noise: singular, so jitter is added and reported, and the gradient stays finite
    Xr = torch.cat([X[:5], X[:5]]).double().requires_grad_()
    with pytest.warns(JitterWarning):
        v = rbf_gaussian_log_density(Xr, ls.double(), s.double(), torch.tensor(0.0, dtype=torch.float64),
                                     T[:10].double())
    v.backward()
    assert torch.isfinite(Xr.grad).all()
    with pytest.raises(NotPositiveDefiniteError, match="latents contains NaN"):
        rbf_gaussian_log_density(X.double() * float("nan"), ls.double(), s.double(), noise.double(), T.double())
