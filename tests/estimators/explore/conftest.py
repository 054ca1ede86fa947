"""Fixtures of the explorer tests: a small dog model trained in seconds on procedural gaits (root q = 3,
so that the dimension selector has a choice; other nodes q = 2)."""

from __future__ import annotations

import pytest
import torch

from estimators.dog import procedural_motions, train_dog_model


@pytest.fixture(scope="session")
def explore_model():
    """The 9-node dog tree on 60 frames of three gait clips, 15 L-BFGS iterations."""
    torch.set_num_threads(1)
    clips = procedural_motions(3, duration=1.0, fps=20.0, seed=5)
    dims = {"root": 3, "legs": 2, "tail": 2, "spine": 2, "head": 2, "back_left_leg": 2, "front_left_leg": 2,
            "back_right_leg": 2, "front_right_leg": 2}
    return train_dog_model(clips, num_frames=60, max_iter=15, latent_dims=dims, seed=0)


@pytest.fixture(scope="session")
def explorer(explore_model):
    from estimators.explore import Explorer

    dm = explore_model
    return Explorer(dm.prior, dm.layout, info=dm.info, grid_size=16)
