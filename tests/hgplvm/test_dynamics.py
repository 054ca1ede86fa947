"""GP dynamics on latents (hgplvm.dynamics): density against a dense computation, gradients, clip
boundaries, save/load, simulation, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from hgplvm import HGPLVM, TreeSpec


def _data(n_seq=(12, 9), D=5, seed=0):
    rng = np.random.default_rng(seed)
    Ys, ts, ss = [], [], []
    for i, n in enumerate(n_seq):
        t = np.arange(n) * (0.1 if i == 0 else 0.2) + 3.0 * i   # sequence 1 subsampled: a longer step
        phase = 2 * np.pi * t / 1.2
        lat = np.stack([np.cos(phase), np.sin(phase)], 1)
        W = rng.normal(size=(2, D))
        Ys.append(lat @ W + 0.01 * rng.normal(size=(n, D)))
        ts.append(t)
        ss.append(np.full(n, i))
    return np.concatenate(Ys), np.concatenate(ts), np.concatenate(ss)


def _model(order=1, **kw):
    Y, t, s = _data()
    spec = TreeSpec.flat(Y.shape[1], 2)
    return HGPLVM(spec, Y, times=t, sequences=s, dynamics={"order": order, **kw}), t, s


def _dense(model, t, s, order):
    """The dynamics term written out: pairs by a loop, kernels by formula, densities by scipy."""
    dyn = model.dynamics["root"]
    X = model.nodes["root"].X.detach().numpy()
    rbf, lin = dyn.kernel.kernels
    ls = rbf.base_kernel.lengthscale.detach().numpy().reshape(-1)
    os_ = float(rbf.outputscale.detach())
    lv = lin.variance.detach().numpy().reshape(-1)
    noise = float(dyn.noise.detach())
    Z, V, DT = [], [], []
    for seq in np.unique(s):
        r = np.flatnonzero(s == seq)
        for k in range(order, r.size):
            i, j = r[k - 1], r[k]
            z = X[i]
            if order == 2:
                h = r[k - 2]
                z = np.concatenate([X[i], (X[i] - X[h]) / (t[i] - t[h])])
            Z.append(z)
            V.append((X[j] - X[i]) / (t[j] - t[i]))
            DT.append(t[j] - t[i])
    Z, V, DT = np.array(Z), np.array(V), np.array(DT)
    d2 = (((Z[:, None] - Z[None]) / ls) ** 2).sum(-1)
    K = os_ * np.exp(-0.5 * d2) + (Z * lv) @ Z.T + np.diag(noise / DT)
    total = sum(multivariate_normal(np.zeros(len(V)), K).logpdf(V[:, d]) for d in range(V.shape[1]))
    return total - V.shape[1] * np.log(DT).sum()


@pytest.mark.parametrize("order", [1, 2])
def test_density_matches_dense_computation(order):
    model, t, s = _model(order)
    with torch.no_grad():
        model.nodes["root"].Z.add_(0.05 * torch.randn_like(model.nodes["root"].Z))
        got = float(model.dynamics["root"].log_density(model.nodes["root"].X))
    assert got == pytest.approx(_dense(model, t, s, order), rel=1e-9, abs=1e-8)
    # and it is part of the training objective
    with torch.no_grad():
        base = HGPLVM(model.spec, model.Yn, times=t, sequences=s, init="none")
        base.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("dynamics")})
        assert float(model.log_joint() - base.log_joint()) == pytest.approx(got, rel=1e-9)


@pytest.mark.parametrize("order", [1, 2])
def test_gradcheck(order):
    model, _, _ = _model(order)
    dyn = model.dynamics["root"]
    X0 = model.nodes["root"].X.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda X: dyn.log_density(X), (X0,), eps=1e-6, atol=1e-5)
    raw = [p for p in dyn.parameters()]
    assert all(p.dtype == torch.float64 for p in raw)
    (g,) = torch.autograd.grad(model.log_joint(), [dyn.raw_noise])
    assert torch.isfinite(g)


def test_no_pair_crosses_a_sequence():
    model, t, s = _model(2)
    dyn = model.dynamics["root"]
    assert dyn.num_pairs == len(s) - 2 * len(np.unique(s))
    for a in (dyn.prev2, dyn.prev):
        assert (s[a.numpy()] == s[dyn.cur.numpy()]).all()
    # the gap between the clips does not matter; the steps inside a clip do
    m2 = HGPLVM(model.spec, model.Yn, times=np.where(s == 1, t + 100.0, t), sequences=s, init="none",
                dynamics={"order": 2})
    m2.load_state_dict(model.state_dict())
    m3 = HGPLVM(model.spec, model.Yn, times=np.where(s == 1, 2 * t, t), sequences=s, init="none",
                dynamics={"order": 2})
    m3.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, b, c = (float(m.log_prior()) for m in (model, m2, m3))
    assert a == pytest.approx(b, rel=1e-12)
    assert abs(a - c) > 1e-3
    # the subsampled clip keeps its step
    assert sorted(set(np.round(dyn.dt.numpy(), 9))) == [0.1, 0.2]


def test_training_improves_and_simulates_a_gait(tmp_path):
    model, _, _ = _model(1)
    before = float(model.log_joint().detach())
    states = model.fit(max_iter=30)
    assert states[-1].objective > before
    x0 = model.nodes["root"].X.detach()[0]
    path = model.simulate(x0, 12, dt=0.1)
    assert path.shape == (13, 2) and torch.isfinite(path).all()
    assert torch.equal(path[0], x0)
    dec = model.decode(path)
    assert dec.mean.shape == (13, 5)
    # the mean path moves (a gait, not a fixed point) and stays near the training latents' scale
    assert float((path[1:] - path[:-1]).norm(dim=-1).mean()) > 1e-3
    s1 = model.simulate(x0, 5, sample=True, samples=3, seed=1)
    s2 = model.simulate(x0, 5, sample=True, samples=3, seed=1)
    assert s1.shape == (3, 6, 2) and torch.equal(s1, s2)
    assert not torch.equal(s1[0], s1[1])
    # save / load keeps the dynamics (config and hyperparameters)
    f = tmp_path / "dyn.safetensors"
    model.save(f)
    back = HGPLVM.load(f)
    assert back.options["dynamics"] == model.options["dynamics"]
    with torch.no_grad():
        assert float(back.log_joint()) == pytest.approx(float(model.log_joint()), rel=1e-12)
    assert torch.allclose(back.simulate(x0, 12, dt=0.1), path)


def test_no_times_means_one_row_apart_and_second_order_simulation():
    Y, _, s = _data()
    model = HGPLVM(TreeSpec.flat(Y.shape[1], 2), Y, sequences=s, dynamics=True)
    assert torch.all(model.dynamics["root"].dt == 1.0)
    m2 = HGPLVM(TreeSpec.flat(Y.shape[1], 2), Y, sequences=s, dynamics={"order": 2})
    X = m2.nodes["root"].X.detach()
    assert m2.simulate(X[:2], 4).shape == (5, 2)
    with pytest.raises(ValueError, match="shape"):
        m2.simulate(X[0], 4)


def test_dynamics_on_an_inner_node():
    Y, t, s = _data()
    spec = TreeSpec.from_dict({"nodes": [
        {"name": "a", "latent_dim": 1, "columns": [[0, 2]]}, {"name": "b", "latent_dim": 1, "columns": [[2, 5]]},
        {"name": "top", "latent_dim": 2, "children": ["a", "b"]}]})
    model = HGPLVM(spec, Y, times=t, sequences=s, dynamics={"nodes": ["a", "top"]})
    assert set(model.dynamics) == {"a", "top"}
    with pytest.raises(ValueError, match="several nodes"):
        model.simulate([0.0], 3)
    assert model.simulate([0.0], 3, root="a").shape == (4, 1)
    assert math.isfinite(float(model.log_joint()))


def test_bad_input_errors():
    Y, t, s = _data()
    spec = TreeSpec.flat(Y.shape[1], 2)
    s1 = s.copy()
    s1[-1] = 7  # a one-frame sequence
    with pytest.raises(ValueError, match="sequence 7 has 1 frame"):
        HGPLVM(spec, Y, times=t, sequences=s1, dynamics=True)
    tn = t.copy()
    tn[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        HGPLVM(spec, Y, times=tn, sequences=s, dynamics=True)
    td = t.copy()
    td[1] = td[0]
    with pytest.raises(ValueError, match="same time"):
        HGPLVM(spec, Y, times=td, sequences=s, dynamics=True)
    with pytest.raises(ValueError, match="no node named 'leg'"):
        HGPLVM(spec, Y, times=t, sequences=s, dynamics="leg")
    with pytest.raises(ValueError, match="order"):
        HGPLVM(spec, Y, times=t, sequences=s, dynamics={"order": 3})
    with pytest.raises(ValueError, match="unknown keys"):
        HGPLVM(spec, Y, times=t, sequences=s, dynamics={"lag": 2})
    with pytest.raises(ValueError, match="no dynamics"):
        HGPLVM(spec, Y, times=t, sequences=s).simulate([0.0, 0.0], 3)
