"""Sparse nodes (hgplvm.sparse): exactness at M = n, the defining formulas, GPy's bound, gradients through
the chunked statistics, and the sparse model through training, decoding, projection, saving and float32."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, TreeSpec
from hgplvm.sparse import SparseLatentNode, kmeans
from tests.conftest import require_data

from .helpers import toy_data, toy_tree

METHODS = ("vfe", "dtc", "fitc")


def sparse_tree(m: int, q: int = 2) -> TreeSpec:
    d = toy_tree(q).to_dict()
    for node in d["nodes"]:
        node["inducing"] = m
    return TreeSpec.from_dict(d)


def twin(exact: HGPLVM, m: int, method: str = "vfe") -> HGPLVM:
    """A sparse copy of ``exact`` (same latents and hyperparameters), inducing inputs from its latents."""
    sp = HGPLVM(sparse_tree(m), exact.Yn, init="none", scaling="none", sparse_method=method)
    missing, unexpected = sp.load_state_dict(exact.state_dict(), strict=False)
    assert not unexpected and all(k.endswith(".inducing") for k in missing)
    for node in sp.nodes.values():
        node.initialise_inducing()
    return sp


@pytest.mark.parametrize("method", METHODS)
def test_inducing_at_training_inputs_reproduces_exact_objective(method):
    Y = toy_data(60)
    exact = HGPLVM(toy_tree(), Y, scaling="none")
    exact.fit(max_iter=8)  # away from the PCA start: trained latents and hyperparameters
    sp = twin(exact, 60, method)
    for name, node in sp.nodes.items():
        assert isinstance(node, SparseLatentNode)
        # M = n: the k-means initialisation is the training latents themselves (in some order)
        got = torch.sort(node.inducing.detach()[:, 0]).values
        want = torch.sort(exact.nodes[name].X.detach()[:, 0]).values
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    with torch.no_grad():
        a, b = float(exact.log_joint()), float(sp.log_joint())
    assert abs(a - b) <= 1e-6 * abs(a), (a, b)
    # the posteriors predict the same
    x = torch.randn(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    da, db = exact.decode(x), sp.decode(x)
    scale = float(da.mean.detach().abs().max())
    assert float((da.mean - db.mean).abs().max()) <= 1e-4 * scale
    assert float((da.var - db.var).abs().max()) <= 1e-4 * float(da.var.abs().max())


def _dense_reference(node: SparseLatentNode, T: torch.Tensor) -> float:
    """The defining formula with dense n x n matrices."""
    X, U = node.X.detach(), node.inducing.detach()
    s = float(node.noise)
    K = node.kernel(X, X).to_dense().detach()
    Kmm = node.kernel(U, U).to_dense().detach()
    Kmm = Kmm + node.jitter * float(Kmm.diagonal().mean()) * torch.eye(U.shape[0], dtype=K.dtype)
    Knm = node.kernel(X, U).to_dense().detach()
    Q = Knm @ torch.linalg.solve(Kmm, Knm.T)
    n, d = T.shape
    if node.method == "fitc":
        C = Q + torch.diag(torch.diagonal(K - Q)) + s * torch.eye(n, dtype=K.dtype)
    else:
        C = Q + s * torch.eye(n, dtype=K.dtype)
    dist = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=K.dtype), covariance_matrix=C)
    value = float(dist.log_prob(T.T).sum())
    if node.method == "vfe":
        value -= 0.5 * d * float(torch.trace(K - Q)) / s
    return value


@pytest.mark.parametrize("method", METHODS)
def test_sparse_density_matches_its_dense_definition(method):
    Y = toy_data(50, seed=2)
    model = HGPLVM(sparse_tree(7), Y, sparse_method=method)
    rng = torch.Generator().manual_seed(0)
    for name, node in model.nodes.items():
        with torch.no_grad():  # inducing inputs away from the data, so that Q differs from K a lot
            node.inducing.add_(0.3 * torch.randn(node.inducing.shape, dtype=torch.float64, generator=rng))
        node.chunk_size = 16  # several chunks
        T = model._targets(name).detach()
        with torch.no_grad():
            got = float(node.log_density(T))
        want = _dense_reference(node, T)
        assert abs(got - want) <= 1e-8 * abs(want), (name, got, want)


def test_vfe_is_a_lower_bound_that_tightens_with_nested_inducing_sets():
    """Real data (CMU walk/jog): the collapsed bound rises to the exact density as inducing points are added."""
    import scipy.io

    path = require_data("cmu", "cmu35WalkJog.mat")
    Y = scipy.io.loadmat(path)["Y"][::8].astype(np.float64)  # 331 frames
    Y = Y[:, Y.std(0) > 1e-9]
    exact = HGPLVM(TreeSpec.flat(Y.shape[1], 3), Y)
    with torch.no_grad():
        target = float(exact.log_joint())
    X = exact.nodes["root"].X.detach()
    perm = torch.randperm(X.shape[0], generator=torch.Generator().manual_seed(0))
    values = []
    for m in (10, 40, 160, X.shape[0]):
        sp = HGPLVM(TreeSpec.from_dict({"nodes": [{"name": "root", "columns": [[0, Y.shape[1]]],
                                                   "latent_dim": 3, "inducing": m}]}), Y)
        sp.load_state_dict(exact.state_dict(), strict=False)
        with torch.no_grad():
            sp.nodes["root"].inducing.copy_(X[perm[:m]])
            values.append(float(sp.log_joint()))
    assert all(a < b for a, b in zip(values, values[1:], strict=False)), values
    assert values[-2] < target
    assert abs(values[-1] - target) <= 1e-6 * abs(target)


def test_vfe_matches_gpy_sparse_gplvm():
    GPy = pytest.importorskip("GPy", reason="GPy is a test-only dependency (pip install hgplvm[test])")
    Y = toy_data(50)
    Y = Y - Y.mean(0)
    rng = np.random.default_rng(3)
    X, Zu = rng.standard_normal((50, 2)), rng.standard_normal((8, 2))
    ls, var, noise = np.array([0.8, 1.7]), 1.3, 0.02
    spec = TreeSpec.from_dict({"nodes": [{"name": "root", "columns": [[0, 7]], "latent_dim": 2, "inducing": 8}],
                               "root_prior": "none"})
    model = HGPLVM(spec, Y, scaling="none", lengthscale_prior=None)
    node = model.nodes["root"]
    node.set_latents(torch.tensor(X))
    with torch.no_grad():
        node.inducing.copy_(torch.tensor(Zu))
    node.kernel.outputscale = var
    node.kernel.base_kernel.lengthscale = torch.tensor(ls)
    node.noise = noise
    node.jitter = 1e-8 / var  # GPy's VarDTC adds an absolute 1e-8 to K_mm
    with torch.no_grad():
        ours = float(model.log_joint())
    gm = GPy.models.SparseGPLVM(Y, 2, X=X.copy(), kernel=GPy.kern.RBF(2, variance=var, lengthscale=ls, ARD=True),
                                num_inducing=8)
    gm.Z[:] = Zu
    gm.likelihood.variance = noise
    theirs = float(np.asarray(gm.log_likelihood()).sum())
    assert abs(ours - theirs) <= 1e-7 * abs(theirs)
    xs = rng.standard_normal((4, 2))
    mu, v = gm.predict(xs, full_cov=False, include_likelihood=False)
    m2, v2 = node.predict(model.posteriors()["root"], torch.tensor(xs))
    np.testing.assert_allclose(m2.detach().numpy(), mu, atol=1e-6)
    np.testing.assert_allclose(v2.detach().numpy(), v[:, 0], atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_checkpointed_chunks_give_the_same_gradients(method):
    Y = toy_data(70)
    a = HGPLVM(sparse_tree(9), Y, sparse_method=method)
    b = HGPLVM(sparse_tree(9), Y, sparse_method=method)
    for node in b.nodes.values():
        node.chunk_size = 16  # 5 checkpointed chunks against one plain pass
    a.log_joint().backward()
    b.log_joint().backward()
    for (name, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
        assert p.grad is not None, name
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-9, atol=1e-9 * float(p.grad.abs().max() + 1))


def test_gradient_with_inducing_tied_to_latents_equals_exact_gradient():
    """At M = n with Z_u = X, dF/dX + dF/dZ_u is the exact density's gradient in X."""
    Y = toy_data(40)
    Y = Y - Y.mean(0)
    exact = HGPLVM(TreeSpec.flat(7, 2, root_prior="none"), Y, scaling="none", lengthscale_prior=None)
    spec = TreeSpec.from_dict({"nodes": [{"name": "root", "columns": [[0, 7]], "latent_dim": 2, "inducing": 40}],
                               "root_prior": "none"})
    sp = HGPLVM(spec, Y, scaling="none", lengthscale_prior=None)
    sp.load_state_dict(exact.state_dict(), strict=False)
    node = sp.nodes["root"]
    with torch.no_grad():
        node.inducing.copy_(node.X)
    exact.log_joint().backward()
    sp.log_joint().backward()
    g_exact = exact.nodes["root"].Z.grad
    g_tied = node.Z.grad + node.inducing.grad
    torch.testing.assert_close(g_tied, g_exact, rtol=1e-5, atol=1e-6 * float(g_exact.abs().max()))
    # and the hyperparameter gradients agree too
    for (name, p), q in zip(exact.nodes["root"].kernel.named_parameters(), node.kernel.parameters(), strict=True):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-5, atol=1e-8, msg=name)


def test_sparse_model_trains_decodes_projects_and_saves(tmp_path):
    Y = toy_data(120)
    model = HGPLVM(sparse_tree(12), Y)
    with torch.no_grad():
        start = float(model.log_joint())
    u0 = {name: node.inducing.detach().clone() for name, node in model.nodes.items()}
    states = model.fit(max_iter=15)
    assert states[-1].objective > start
    post = model.posteriors()
    for name, node in model.nodes.items():
        assert not torch.equal(node.inducing.detach(), u0[name])  # the inducing inputs are trained
        torch.testing.assert_close(post[name].X, node.inducing.detach())
        assert post[name].X.shape == (12, 2) and post[name].alpha.shape[0] == 12
        assert post[name].Kinv.shape == (12, 12)
    dec = model.decode(model.nodes["root"].X[:5].detach())
    assert dec.mean.shape == (5, 7) and bool((dec.var > 0).all())
    rms = float((dec.mean - torch.as_tensor(Y[:5])).pow(2).mean().sqrt())
    assert rms < 0.5 * float(torch.as_tensor(Y).std())  # decoding the training latents reconstructs the frames
    mask = np.ones(7, dtype=bool)
    mask[3:] = False  # the lower part missing
    proj = model.project(Y[10:14], mask, starts=2, max_iter=20)
    assert proj.mean.shape == (4, 7) and bool(torch.isfinite(proj.log_prob).all())
    path = tmp_path / "sparse.safetensors"
    model.save(path)
    back = HGPLVM.load(path)
    assert all(isinstance(n, SparseLatentNode) for n in back.nodes.values())
    assert back.nodes["upper"].method == "vfe" and back.nodes["upper"].num_inducing == 12
    with torch.no_grad():
        assert float(back.log_joint()) == pytest.approx(float(model.log_joint()), rel=1e-12)
    torch.testing.assert_close(back.decode(dec.latents["root"]).mean, dec.mean)


def test_method_option_is_saved(tmp_path):
    model = HGPLVM(sparse_tree(10), toy_data(40), sparse_method="fitc")
    assert all(n.method == "fitc" for n in model.nodes.values())
    model.save(tmp_path / "m.safetensors")
    assert HGPLVM.load(tmp_path / "m.safetensors").nodes["root"].method == "fitc"


def test_float32_sparse_and_exact():
    Y = toy_data(100)
    for spec in (sparse_tree(10), toy_tree()):
        model = HGPLVM(spec, Y, dtype=torch.float32)
        assert all(p.dtype == torch.float32 for p in model.parameters())
        with torch.no_grad():
            start = float(model.log_joint())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # float32 Cholesky may need (reported) jitter
            states = model.fit(max_iter=10)
        assert math.isfinite(states[-1].objective) and states[-1].objective > start
        dec = model.decode(model.nodes["root"].X[:3].detach())
        assert dec.mean.dtype == torch.float32 and bool(torch.isfinite(dec.var).all())


def test_float32_close_to_float64():
    Y = toy_data(80)
    m64 = HGPLVM(sparse_tree(10), Y)
    m32 = HGPLVM(sparse_tree(10), Y, dtype=torch.float32)
    with torch.no_grad():
        a, b = float(m64.log_joint()), float(m32.log_joint())
    assert abs(a - b) <= 1e-3 * abs(a)


def test_bad_input():
    Y = toy_data(30)
    with pytest.raises(ValueError, match="num_inducing"):
        HGPLVM(sparse_tree(31), Y)
    with pytest.raises(ValueError, match="sparse method"):
        HGPLVM(sparse_tree(5), Y, sparse_method="nystrom")
    node = SparseLatentNode("a", 20, 2, num_inducing=4)
    with pytest.raises(ValueError, match="targets"):
        node.log_density(torch.zeros(19, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="chunk_size"):
        SparseLatentNode("a", 20, 2, num_inducing=4, chunk_size=0)


def test_kmeans_centres_the_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0]], dtype=torch.float64)
    X = torch.cat([c + 0.1 * torch.randn(50, 2, dtype=torch.float64, generator=g) for c in centres])
    C = kmeans(X, 3, seed=1)
    d = torch.cdist(centres, C).min(1).values
    assert float(d.max()) < 0.1
    with pytest.raises(ValueError):
        kmeans(X, 151)


def test_training_variance_of_a_sparse_node_is_its_prediction_at_the_training_latents():
    exact = HGPLVM(toy_tree(), toy_data(40), scaling="none")
    sp = twin(exact, 12)
    posts = sp.posteriors()
    for name, node in sp.nodes.items():
        want = node.predict(posts[name], node.X.detach(), with_var=True, include_noise=True)[1]
        torch.testing.assert_close(node.training_variance(posts[name]), want)
