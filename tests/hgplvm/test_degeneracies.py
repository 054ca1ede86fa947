"""The scale degeneracy of joint MAP (docs/reference_results.md pitfall 3) and how the model pins it.

Scaling a child's latents by c, its lengthscales by c and its parent's signal and noise variances by c^2
leaves the child's density unchanged and raises the parent's by -n d log c: unbounded as c -> 0. With
standardised non-root latents (the default) the same move changes nothing.
"""

from __future__ import annotations

import torch

from hgplvm import HGPLVM

from .helpers import toy_data, toy_tree


def _shrink(model: HGPLVM, c: float) -> None:
    with torch.no_grad():
        for child in ("upper", "lower"):
            node = model.nodes[child]
            node.Z.mul_(c)
            k = node.kernel.base_kernel
            k.lengthscale = k.lengthscale * c
        root = model.nodes["root"]
        root.kernel.outputscale = root.kernel.outputscale * c**2
        root.noise = float(root.noise) * c**2


def test_unpinned_latents_make_the_objective_unbounded():
    model = HGPLVM(toy_tree(), toy_data(30), standardise_latents=False, lengthscale_prior=None)
    f = [float(model.log_joint())]
    for _ in range(3):
        _shrink(model, 0.5)
        f.append(float(model.log_joint()))
    n, d = 30, 4  # the root's targets: 30 frames x (2 + 2) child latent columns
    gains = [b - a for a, b in zip(f, f[1:], strict=False)]
    for g in gains:
        assert abs(g - n * d * torch.log(torch.tensor(2.0)).item()) < 1e-6 * abs(g)


def test_standardised_latents_pin_the_scale():
    model = HGPLVM(toy_tree(), toy_data(30), lengthscale_prior=None)
    f0 = float(model.log_joint())
    _shrink(model, 0.1)
    # the child latents are unchanged (standardised), so shrinking only hurts: lengthscales and the parent's
    # variances no longer match their targets
    assert float(model.log_joint()) < f0
    assert torch.allclose(model.nodes["upper"].X.std(0, unbiased=False), torch.ones(2, dtype=torch.float64))
