"""Fixtures of the estimators tests: a tiny dog model trained on procedural gaits (seconds). The thread
pinning of every test is tests/conftest.py's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.dog import DogModel, procedural_motions, train_dog_model


@pytest.fixture(scope="session")
def gait_clips():
    """Six procedural clips (walk, trot, canter twice), 1.5 s at 20 fps: the first four train, two test."""
    return procedural_motions(6, duration=1.5, fps=20.0, seed=3)


@pytest.fixture(scope="session")
def tiny_model(gait_clips) -> DogModel:
    """The 9-node dog tree (q = 2) on 80 frames of four gait clips, 25 L-BFGS iterations."""
    torch.set_num_threads(1)
    return train_dog_model(gait_clips[:4], num_frames=80, max_iter=25, latent_dims=2, seed=0)


@pytest.fixture(scope="session")
def test_truth(gait_clips, tiny_model):
    """World joints (T, 27, 3) of the two held-out gait clips, every 2nd frame."""
    return np.concatenate([m.subsample(2).positions(include_end_sites=True) for m in gait_clips[4:]])
