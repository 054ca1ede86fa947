"""Real data: CMU subject 35 walk/jog with a body-part tree (bench/cmu.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.cmu import cmu_tree_spec, load_cmu35, pca_reconstruct, rms
from hgplvm import HGPLVM
from tests.conftest import require_data


@pytest.fixture(scope="module")
def cmu():
    path = require_data("cmu", "cmu35WalkJog.mat")
    return load_cmu35(path)


@pytest.fixture(scope="module")
def trained(cmu):
    Y, _, _, parts = cmu
    model = HGPLVM(cmu_tree_spec(parts), Y[::8])
    f0 = float(model.log_joint().detach())
    states = model.fit(max_iter=40)
    return model, f0, states


def test_training_raises_objective_from_pca_start(trained):
    model, f0, states = trained
    assert states[-1].objective > f0 + 0.1 * abs(f0)
    objs = [s.objective for s in states]
    assert max(objs) == pytest.approx(float(model.log_joint().detach()), rel=1e-9)


def test_projection_reconstructs_held_out_frames(cmu, trained):
    Y, Yt, _, parts = cmu
    model, _, _ = trained
    Yt = Yt[::4]
    full = model.project(Yt, max_iter=30)
    err_full = rms(full.mean.numpy(), Yt)
    assert err_full < 0.5 * Yt.std(0).mean(), err_full  # far below the data's spread
    mask = np.ones(Y.shape[1], bool)
    mask[parts["left_leg"]] = False
    part = model.project(Yt, mask, max_iter=30)
    err_tree = rms(part.mean.numpy(), Yt, ~mask)
    err_pca = rms(pca_reconstruct(Y[::8], Yt, 2, mask), Yt, ~mask)
    assert err_tree < err_pca, (err_tree, err_pca)
    assert torch.isfinite(part.var).all()
