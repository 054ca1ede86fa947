from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, TrainingWarning, TreeSpec

from .helpers import toy_data, toy_tree


def test_objective_gradients_agree_with_finite_differences():
    Y = toy_data(25)
    model = HGPLVM(toy_tree(), Y)
    params = list(model.parameters())

    def f(*values):
        with torch.no_grad():
            for p, v in zip(params, values, strict=True):
                p.copy_(v)
        return model.log_joint()

    # gradcheck perturbs copies; evaluate the model's objective as a function of all parameters
    base = [p.detach().clone() for p in params]

    def objective(*values):
        saved = [p.data for p in params]
        for p, v in zip(params, values, strict=True):
            p.data = v
        try:
            return model.log_joint()
        finally:
            for p, s in zip(params, saved, strict=True):
                p.data = s

    inputs = tuple(b.clone().requires_grad_(True) for b in base)

    def wrapped(*values):
        for p, v in zip(params, values, strict=True):
            p.data = v
        return model.log_joint()

    # autograd through the model's parameters: compare analytic gradient with central differences
    model.zero_grad()
    model.log_joint().backward()
    eps = 1e-6
    rng = np.random.default_rng(0)
    for p in params:
        g = p.grad.reshape(-1)
        idx = rng.choice(g.numel(), size=min(6, g.numel()), replace=False)
        for i in idx:
            with torch.no_grad():
                flat = p.data.view(-1)
                old = float(flat[i])
                flat[i] = old + eps
                up = float(model.log_joint())
                flat[i] = old - eps
                down = float(model.log_joint())
                flat[i] = old
            fd = (up - down) / (2 * eps)
            assert abs(fd - float(g[i])) <= 1e-5 * max(1.0, abs(fd)), (p.shape, i, fd, float(g[i]))
    del f, objective, inputs, wrapped


def test_gradcheck_of_node_density_in_latents_and_hyperparameters():
    Y = torch.tensor(toy_data(15), dtype=torch.float64)
    model = HGPLVM(toy_tree(), Y)
    node = model.nodes["upper"]
    T = model.Yn[:, :3]
    ls0 = node.kernel.base_kernel.raw_lengthscale.detach().clone()

    def fn(Z, raw_ls, raw_noise):
        node.Z.data = Z
        node.kernel.base_kernel.raw_lengthscale.data = raw_ls
        node.raw_noise.data = raw_noise
        return node.log_density(T)

    # gradcheck needs the inputs to be the leaves autograd sees: route them through the parameters
    Z = node.Z.detach().clone().requires_grad_(True)
    raw_noise = node.raw_noise.detach().clone().requires_grad_(True)

    def fn2(Z, raw_ls, raw_noise):
        X = node.latent_transform(Z)
        ls = node.kernel.base_kernel.raw_lengthscale_constraint.transform(raw_ls)
        d2 = (((X[:, None, :] - X[None, :, :]) / ls) ** 2).sum(-1)
        K = node.outputscale.detach() * torch.exp(-0.5 * d2)
        K = K + node.raw_noise_constraint.transform(raw_noise) * torch.eye(15, dtype=K.dtype)
        from hgplvm.linalg import gaussian_log_density

        return gaussian_log_density(K, T)

    assert torch.autograd.gradcheck(fn2, (Z, ls0.clone().requires_grad_(True), raw_noise), eps=1e-6, atol=1e-5)
    # and the module's own path gives the same value as the hand-written one
    assert math.isclose(float(fn(Z.detach(), ls0, raw_noise.detach())), float(fn2(Z, ls0, raw_noise)), rel_tol=1e-10)


def test_training_improves_objective_and_reports_states():
    model = HGPLVM(toy_tree(), toy_data(50))
    with torch.no_grad():
        f0 = float(model.log_joint())
    states = model.fit(max_iter=30)
    assert states, "fit yielded no states"
    assert states[-1].objective > f0 + 10
    assert [s.step for s in states] == list(range(1, len(states) + 1))
    assert states[-1].status in {"max_iter", "converged"}
    assert math.isclose(states[-1].objective, float(model.log_joint().detach()), rel_tol=1e-9)


def test_non_root_latents_keep_unit_scale():
    model = HGPLVM(toy_tree(), toy_data(50))
    model.fit(max_iter=40)
    for name in ("upper", "lower"):
        X = model.nodes[name].X.detach()
        assert torch.allclose(X.std(0, unbiased=False), torch.ones(2, dtype=X.dtype), atol=1e-8)
        assert torch.allclose(X.mean(0), torch.zeros(2, dtype=X.dtype), atol=1e-8)


def test_iter_fit_early_break_keeps_best_state():
    model = HGPLVM(toy_tree(), toy_data(40))
    it = model.iter_fit(max_iter=50)
    best = -math.inf
    for s in it:
        best = max(best, s.objective)
        if s.step == 5:
            break
    it.close()
    assert float(model.log_joint().detach()) == pytest.approx(best, rel=1e-12)


def test_nonfinite_step_restores_best_state(monkeypatch):
    model = HGPLVM(toy_tree(), toy_data(40))
    model.fit(max_iter=3)
    good = float(model.log_joint().detach())
    calls = {"n": 0}
    original = model.log_likelihood

    def flaky():
        calls["n"] += 1
        v = original()
        return v * float("nan") if calls["n"] > 4 else v

    monkeypatch.setattr(model, "log_likelihood", flaky)
    with pytest.warns(TrainingWarning, match="non-finite"):
        states = model.fit(max_iter=10)
    monkeypatch.undo()
    assert all(math.isfinite(s.objective) for s in states)
    assert float(model.log_joint().detach()) >= good - 1e-9
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_decode_reconstructs_training_frames_and_is_differentiable():
    Y = toy_data(60)
    model = HGPLVM(toy_tree(), Y)
    model.fit(max_iter=60)
    xr = model.nodes["root"].X.detach()[:10].clone().requires_grad_(True)
    dec = model.decode(xr)
    assert dec.mean.shape == (10, 7) and dec.var.shape == (10, 7)
    assert (dec.var > 0).all()
    rms = float((dec.mean.detach() - torch.tensor(Y[:10])).pow(2).mean().sqrt())
    assert rms < 0.15, rms
    dec.mean.sum().backward()
    assert xr.grad is not None and torch.isfinite(xr.grad).all() and xr.grad.abs().sum() > 0


def test_flat_model_is_a_one_node_tree():
    Y = toy_data(40)
    model = HGPLVM(TreeSpec.flat(7, 2), Y)
    f0 = float(model.log_joint().detach())
    model.fit(max_iter=20)
    assert float(model.log_joint().detach()) > f0
    dec = model.decode(model.nodes["root"].X.detach()[:3])
    assert dec.mean.shape == (3, 7)


def test_projection_fills_in_a_masked_part():
    Y = toy_data(80)
    model = HGPLVM(toy_tree(), Y[::2])
    model.fit(max_iter=80)
    Ynew = Y[1::2][:15]
    mask = np.ones(7, dtype=bool)
    mask[3:] = False
    full = model.project(Ynew)
    part = model.project(Ynew, mask)
    err_full = float((full.mean - torch.tensor(Ynew)).pow(2).mean().sqrt())
    err_missing = float((part.mean[:, 3:] - torch.tensor(Ynew[:, 3:])).pow(2).mean().sqrt())
    assert err_full < 0.1, err_full
    assert err_missing < 0.2, err_missing  # the data's spread is ~0.7
    assert set(part.latents) == {"root", "upper", "lower"}
    # missing entries may be NaN when masked
    Ynan = Ynew.copy()
    Ynan[:, 3:] = np.nan
    again = model.project(Ynan, mask)
    assert torch.allclose(again.mean, part.mean)


def test_gp_time_root_prior_and_multiple_roots():
    Y = toy_data(40)
    times = np.arange(40) / 30.0
    spec = toy_tree().to_dict()
    spec["root_prior"] = "gp_time"
    model = HGPLVM(TreeSpec.from_dict(spec), Y, times=times)
    model.fit(max_iter=10)
    assert math.isfinite(float(model.log_joint().detach()))
    d = toy_tree().to_dict()
    d["nodes"][2]["rows"] = [[0, 20]]
    d["nodes"].append({"name": "root2", "children": ["upper", "lower"], "latent_dim": 2, "rows": [[20, 40]]})
    two = HGPLVM(TreeSpec.from_dict(d), Y)
    assert two.nodes["root"].X.shape == (20, 2) and two.nodes["root2"].X.shape == (20, 2)
    f0 = float(two.log_joint().detach())
    two.fit(max_iter=15)
    assert float(two.log_joint().detach()) > f0
    with pytest.raises(ValueError, match="several roots"):
        two.decode(torch.zeros(1, 2))
    p = two.project(Y[25:30])
    assert set(p.root) <= {"root", "root2"}


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda Y: (toy_tree(), np.where(np.arange(Y.size).reshape(Y.shape) == 17, np.nan, Y)), "non-finite values.*row 2, column 3"),
        (lambda Y: (toy_tree(), np.where(np.arange(Y.size).reshape(Y.shape) == 3, np.inf, Y)), "non-finite"),
        (lambda Y: (toy_tree(), Y[:, :6]), "Y has 6 columns"),
        (lambda Y: (toy_tree(), Y[:2]), "too few frames"),
        (lambda Y: (toy_tree(), Y[:, 0]), "2-D array"),
        (lambda Y: ({"nodes": [{"name": "r", "columns": [[0, 7]], "latent_dim": 0}]}, Y), "latent_dim"),
    ],
)
def test_bad_input_is_a_clear_value_error(make, message):
    spec, Y = make(toy_data(20))
    with pytest.raises(ValueError, match=message):
        HGPLVM(spec, Y)


def test_projection_bad_input():
    model = HGPLVM(toy_tree(), toy_data(20))
    with pytest.raises(ValueError, match=r"\(B, 7\)"):
        model.project(np.zeros((2, 5)))
    Y = toy_data(20)[:2]
    Y[0, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite observed value at row 0, column 1"):
        model.project(Y)
    with pytest.raises(ValueError, match="no observed column"):
        model.project(Y, np.zeros(7, dtype=bool))
    with pytest.raises(ValueError, match="no rows"):
        model.project(np.zeros((0, 7)))


@pytest.mark.parametrize("floor", [1.0, 2.0])
def test_training_with_a_lengthscale_floor_of_one_or_more_takes_finite_steps(floor):
    # the initial lengthscale (1) on or below the floor made the raw parameter infinite: 0 iterations
    model = HGPLVM(toy_tree(), toy_data(40), lengthscale_floor=floor)
    for node in model.nodes.values():
        assert torch.isfinite(node.kernel.base_kernel.raw_lengthscale).all()
        assert (node.lengthscale > floor).all()
    with torch.no_grad():
        f0 = float(model.log_joint())
    assert math.isfinite(f0)
    states = model.fit(max_iter=5)
    assert len(states) == 5 and math.isfinite(states[-1].objective) and states[-1].objective > f0


def test_projection_missing_mode_keeps_a_hidden_leaf_where_its_gp_is_sure():
    Y = toy_data(80)
    model = HGPLVM(toy_tree(), Y[::2])
    model.fit(max_iter=60)
    Ynew = Y[1::2][:15]
    mask = np.ones(7, dtype=bool)
    mask[3:] = False
    marg = model.project(Ynew, mask)
    mode = model.project(Ynew, mask, missing="mode")
    # "mode" counts the hidden columns' log predictive variance: it can only lower that variance
    # relative to the marginal solution (up to the optimiser), and still fills the part in
    assert float(mode.var[:, 3:].mean()) <= float(marg.var[:, 3:].mean()) * 1.01
    err = float((mode.mean[:, 3:] - torch.tensor(Ynew[:, 3:])).pow(2).mean().sqrt())
    assert err < 0.2, err
    # with every column observed the two coincide
    full_a, full_b = model.project(Ynew), model.project(Ynew, missing="mode")
    assert torch.allclose(full_a.mean, full_b.mean)
    with pytest.raises(ValueError, match="missing must be"):
        model.project(Ynew, mask, missing="impute")


def test_training_variance_is_the_predictive_variance_at_the_training_latents_and_kinv_is_lazy():
    m = HGPLVM(toy_tree(), toy_data(50))
    m.fit(max_iter=6)
    posts = m.posteriors()
    assert all(p._Kinv is None for p in posts.values())          # the means never need the inverse
    m.decode(torch.zeros(3, 2, dtype=torch.float64), with_var=False)
    assert all(p._Kinv is None for p in posts.values())
    for name, node in m.nodes.items():
        post = posts[name]
        for noise in (True, False):
            want = node.predict(post, post.X, with_var=True, include_noise=noise)[1]
            got = node.training_variance(post, include_noise=noise)
            torch.testing.assert_close(got, want, rtol=1e-8, atol=1e-12)
        # a Cholesky jitter on the diagonal is read off L: still the variance predict() gives with that L
        L = torch.linalg.cholesky(node.covariance(post.X.detach()).detach() + 1e-3 * torch.eye(50, dtype=torch.float64))
        jittered = type(post)(post.X, L, torch.cholesky_solve(m._targets(name).detach(), L))
        torch.testing.assert_close(node.training_variance(jittered), node.predict(jittered, post.X, include_noise=True)[1],
                                   rtol=1e-8, atol=1e-12)
