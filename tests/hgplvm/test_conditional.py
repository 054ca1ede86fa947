"""The particle conditional of hidden leaves (hgplvm.conditional) and project(missing="conditional*")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, TreeSpec
from hgplvm.conditional import LeafConditional, latent_spacing

N = 48


def _circle_model() -> tuple[HGPLVM, np.ndarray]:
    """Root -> leaves a (cols 0:2) and b (cols 2:4) with hand-set latents and kernels, no training.

    Frame n has phase t_n; leaf a's data (cos t, sin t), leaf b's (cos 2t, sin 2t); each leaf's latent is
    sqrt(2) times its data (a unit-variance circle: a shell with an empty centre). The root's latents are
    all (nearly) equal, so its GP mean of the children is (nearly) their average: the centre of b's latent
    space, the hole. The parent's mean cannot recover b from a; the training frames can.
    """
    t = np.linspace(0, 2 * np.pi, N, endpoint=False)
    Y = np.c_[np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)]
    spec = TreeSpec.from_dict({"nodes": [
        {"name": "a", "columns": [[0, 2]], "latent_dim": 2},
        {"name": "b", "columns": [[2, 4]], "latent_dim": 2},
        {"name": "root", "children": ["a", "b"], "latent_dim": 1},
    ]})
    model = HGPLVM(spec, Y)
    with torch.no_grad():
        for leaf, cols in (("a", [0, 1]), ("b", [2, 3])):
            node = model.node(leaf)
            node.set_latents(torch.as_tensor(Y[:, cols] * math.sqrt(2)))
            node.kernel.base_kernel.lengthscale = torch.full((1, 2), 0.6, dtype=torch.float64)
            node.kernel.outputscale = torch.tensor(1.0, dtype=torch.float64)
            node.noise = 1e-4
        root = model.node("root")
        root.set_latents(torch.as_tensor(np.linspace(-1e-3, 1e-3, N)[:, None]))
        root.kernel.base_kernel.lengthscale = torch.ones((1, 1), dtype=torch.float64)
        root.noise = 1e-2
    return model, t


def test_log_density_matches_a_direct_computation():
    model, _ = _circle_model()
    cond = LeafConditional(model, bandwidth=1.5, hidden_bandwidth=0.7)
    rng = np.random.default_rng(0)
    B = 5
    lat = {leaf: torch.as_tensor(rng.standard_normal((B, 2))) for leaf in cond.leaves}
    hidden = torch.tensor([[False, True], [True, False], [False, True], [False, False], [True, False]])
    got = cond.log_density(lat, hidden).numpy()
    X = {leaf: model.node(leaf).X.detach().numpy() for leaf in cond.leaves}
    h = {leaf: latent_spacing(torch.as_tensor(X[leaf])) for leaf in cond.leaves}
    for r in range(B):
        vis = [leaf for k, leaf in enumerate(cond.leaves) if not hidden[r, k]]
        hid = [leaf for k, leaf in enumerate(cond.leaves) if hidden[r, k]]
        if not hid:
            assert got[r] == 0.0
            continue
        # weights: product of Gaussian kernels of the visible leaves, normalised over the frames
        logk = np.zeros(N)
        for leaf in vis:
            s2 = (1.5 * h[leaf]) ** 2
            logk += -((lat[leaf][r].numpy() - X[leaf]) ** 2).sum(1) / (2 * s2) - math.log(2 * math.pi * s2)
        w = np.exp(logk - logk.max())
        w /= w.sum()
        dens = np.zeros(N)
        for n in range(N):
            p = 1.0
            for leaf in hid:
                t2 = (0.7 * h[leaf]) ** 2
                d2 = ((lat[leaf][r].numpy() - X[leaf][n]) ** 2).sum()
                p *= math.exp(-d2 / (2 * t2)) / (2 * math.pi * t2)
            dens[n] = w[n] * p
        assert got[r] == pytest.approx(math.log(dens.sum()), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("weights", ["latents", "features"])
def test_gradients_match_finite_differences(weights):
    model, _ = _circle_model()
    cond = LeafConditional(model, bandwidth=3.0, neighbours=20 if weights == "features" else None, weights=weights)
    rng = np.random.default_rng(1)
    xa = torch.tensor(rng.standard_normal((3, 2)), requires_grad=True)
    xb = torch.tensor(rng.standard_normal((3, 2)), requires_grad=True)
    hidden = torch.tensor([[False, True], [True, False], [False, True]])
    assert torch.autograd.gradcheck(lambda a, b: cond.log_density({"a": a, "b": b}, hidden), (xa, xb))


def test_hidden_leaf_is_recovered_by_the_conditional_and_not_by_the_parent_mean():
    model, _ = _circle_model()
    rng = np.random.default_rng(2)
    t = rng.uniform(0, 2 * np.pi, 8)
    Y = np.c_[np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)]
    mask = np.array([True, True, False, False])
    errs = {}
    for missing in ("marginal", "conditional", "conditional_mean"):
        kw = {} if missing == "marginal" else {"conditional": {"bandwidth": 1.0}}
        proj = model.project(Y, mask, starts=2, max_iter=15, missing=missing, **kw)
        errs[missing] = float(np.linalg.norm(proj.mean[:, 2:].detach().numpy() - Y[:, 2:], axis=1).mean())
    # the parent's mean is the centre of b's latent space: b decodes to (nearly) its mean, an error ~ 1
    assert errs["marginal"] > 0.4
    assert errs["conditional"] < 0.25
    assert errs["conditional_mean"] < 0.25
    # the observed leaf is fitted either way
    proj = model.project(Y, mask, starts=2, max_iter=15, missing="conditional")
    assert np.abs(proj.mean[:, :2].detach().numpy() - Y[:, :2]).max() < 0.1


def test_best_particle_and_expectation():
    model, t = _circle_model()
    cond = LeafConditional(model, bandwidth=1.0, neighbours=5)
    k = 7
    lat = {"a": model.node("a").X.detach()[k:k + 1], "b": torch.zeros(1, 2, dtype=torch.float64)}
    hidden = torch.tensor([[False, True]])
    assert int(cond.best_particle(lat, hidden)[0]) == k
    mean_b = cond.expectation(cond.training_means("b"), lat, hidden)
    assert mean_b.shape == (1, 2)
    assert float((mean_b - cond.training_means("b")[k]).norm()) < 0.3


def test_bad_input_gets_clear_errors():
    model, _ = _circle_model()
    cond = LeafConditional(model)
    lat = {leaf: torch.zeros(2, 2, dtype=torch.float64) for leaf in cond.leaves}
    with pytest.raises(ValueError, match="every leaf hidden"):
        cond.log_density(lat, torch.tensor([[False, True], [True, True]]))
    with pytest.raises(ValueError, match="boolean mask"):
        cond.log_density(lat, torch.zeros(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="lack the leaf"):
        cond.log_density({"a": lat["a"]}, torch.zeros(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="positive"):
        LeafConditional(model, bandwidth=0.0)
    with pytest.raises(ValueError, match="adaptive"):
        LeafConditional(model, adaptive=True)
    with pytest.raises(ValueError, match="weights"):
        LeafConditional(model, weights="joints")
    flat = HGPLVM(TreeSpec.flat(4, 2), np.random.default_rng(0).standard_normal((10, 4)))
    with pytest.raises(ValueError, match="at least two leaves"):
        LeafConditional(flat)
    with pytest.raises(ValueError, match="free='all'"):
        model.project(np.zeros((1, 4)), np.array([True, True, False, False]), missing="conditional", free="root")
    with pytest.raises(ValueError, match="missing must be one of"):
        model.project(np.zeros((1, 4)), missing="hole")


def test_the_default_projection_uses_the_conditional_only_for_a_wholly_hidden_leaf():
    model, _ = _circle_model()
    t = np.array([0.3, 2.0, 4.1])
    Y = np.c_[np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)]
    mask = np.array([True, True, False, False])
    kw = {"starts": 2, "max_iter": 10}
    default = model.project(Y, mask, **kw)
    cmean = model.project(Y, mask, missing="conditional_mean", **kw)
    assert torch.equal(default.mean, cmean.mean)
    assert float((default.mean[:, 2:] - torch.as_tensor(Y[:, 2:])).norm(dim=1).max()) < 0.25
    full, marg = model.project(Y, **kw), model.project(Y, missing="marginal", **kw)
    assert torch.equal(full.mean, marg.mean)
    part = np.array([True, True, True, False])  # no leaf wholly hidden: the marginal projection
    assert torch.equal(model.project(Y, part, **kw).mean, model.project(Y, part, missing="marginal", **kw).mean)
