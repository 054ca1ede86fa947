"""The fused RBF mean kernel of estimators.decoding (GPMean, _RBFMeanFn) and the tree decoder's column order."""

from __future__ import annotations

import pytest
import torch

from estimators import decoding
from estimators.decoding import GPMean, TreeDecoder


def _plain_mean(model, name, x):
    """exp(-|x - X|^2 / 2 in lengthscale units) @ (alpha * outputscale): the textbook computation."""
    node = model.node(name)
    post = model.posteriors()[name]
    ls = node.lengthscale.detach().reshape(-1).to(x.dtype)
    d2 = (((x[:, None, :] - post.X.to(x.dtype)[None]) / ls) ** 2).sum(-1)
    return torch.exp(-0.5 * d2) @ (post.alpha * node.outputscale.detach()).to(x.dtype)


@pytest.mark.parametrize("block", [4, 128])
def test_fused_mean_matches_the_plain_computation_over_several_blocks(tiny_model, block, monkeypatch):
    monkeypatch.setattr(decoding._RBFMeanFn, "block", block)
    g = torch.Generator().manual_seed(3)
    for name in ("root", "legs", "head"):
        node = tiny_model.prior.node(name)
        X = tiny_model.prior.latents[name]
        x = X[torch.randint(0, X.shape[0], (300,), generator=g)] + 0.3 * torch.randn(300, node.latent_dim, generator=g,
                                                                                        dtype=X.dtype)
        x = x.to(torch.float64)
        ref = _plain_mean(tiny_model.prior, name, x)
        m64 = GPMean(tiny_model.prior, name, torch.float64)(x)
        assert torch.allclose(m64, ref, rtol=1e-10, atol=1e-10 * float(ref.abs().max()))
        m32 = GPMean(tiny_model.prior, name, torch.float32)(x.float())
        assert float((m32.double() - ref).abs().max()) < 1e-4 * max(1.0, float(ref.abs().max()))
        # the gradient: against autograd of the plain computation, and gradcheck (float64) across blocks
        xr = x[:11].clone().requires_grad_(True)
        (g1,) = torch.autograd.grad((GPMean(tiny_model.prior, name)(xr) ** 2).sum(), xr)
        xp = x[:11].clone().requires_grad_(True)
        (g2,) = torch.autograd.grad((_plain_mean(tiny_model.prior, name, xp) ** 2).sum(), xp)
        assert torch.allclose(g1, g2, rtol=1e-9, atol=1e-9 * float(g2.abs().max()))
        assert torch.autograd.gradcheck(GPMean(tiny_model.prior, name), (x[:9].clone().requires_grad_(True),))


def test_tree_decoder_concatenates_contiguous_leaves_as_the_gather_does(tiny_model):
    dec = TreeDecoder(tiny_model.prior, "all", dtype=torch.float64)
    assert dec._leaf_order is not None  # the dog layout: every leaf a contiguous block of columns
    idx = torch.arange(0, tiny_model.prior.num_frames, 7)
    z = {k: v + 0.05 for k, v in dec.pool_latents(idx).items()}
    fast = dec.features(z)
    dec._leaf_order = None
    assert torch.equal(dec.features(z), fast)


def test_decoders_share_the_models_cache_until_its_parameters_change(tiny_model, tmp_path):
    from estimators.dog import DogModel

    path = tmp_path / "m.safetensors"
    tiny_model.save(path)
    prior = DogModel.load(path).prior  # a copy: its parameters are changed below
    d1, d2 = TreeDecoder(prior, "all"), TreeDecoder(prior, "all")
    assert d1.means["legs"] is d2.means["legs"] and d1._train["legs"] is d2._train["legs"]
    node = prior.node("legs")
    with torch.no_grad():  # an in-place change of a parameter: new latents, noise and GP means
        node.Z[0].add_(1.0)
        node.raw_noise.add_(0.5)
    d3 = TreeDecoder(prior, "all")
    assert d3.means["legs"] is not d1.means["legs"]
    assert torch.allclose(d3._train["legs"], prior.latents["legs"]) and d3._noise["legs"] == float(node.noise)
    assert d3._noise["legs"] != d1._noise["legs"] and not torch.allclose(d3._train["legs"], d1._train["legs"])
