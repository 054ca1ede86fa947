"""The one-node model's objective equals GPy's GPLVM objective for the same X, kernel and data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, TreeSpec

from .helpers import toy_data

GPy = pytest.importorskip("GPy", reason="GPy is a test-only dependency (pip install hgplvm[test])")


def test_one_node_objective_matches_gpy():
    Y = toy_data(50)
    Y = Y - Y.mean(0)
    rng = np.random.default_rng(3)
    X = rng.standard_normal((50, 2))
    ls, var, noise = np.array([0.8, 1.7]), 1.3, 0.02
    model = HGPLVM(TreeSpec.flat(7, 2, root_prior="none"), Y, scaling="none", lengthscale_prior=None)
    node = model.nodes["root"]
    node.set_latents(torch.tensor(X))
    node.kernel.outputscale = var
    node.kernel.base_kernel.lengthscale = torch.tensor(ls)
    node.noise = noise
    ours = float(model.log_joint().detach())

    kern = GPy.kern.RBF(2, variance=var, lengthscale=ls, ARD=True)
    gm = GPy.models.GPLVM(Y, 2, X=X.copy(), kernel=kern)
    gm.likelihood.variance = noise
    theirs = float(gm.log_likelihood())
    assert abs(ours - theirs) <= 1e-6 * abs(theirs)

    # and the gradient with respect to the latents
    model.zero_grad()
    model.log_joint().backward()
    ours_gx = node.Z.grad.numpy()
    gm.parameters_changed()
    theirs_gx = np.array(gm.X.gradient)  # gradient of the log likelihood
    # GPy adds a fixed 1e-8 jitter to K + noise I, which moves gradients by ~1e-6 relative
    np.testing.assert_allclose(ours_gx, theirs_gx, rtol=1e-5, atol=1e-6 * np.abs(theirs_gx).max())
