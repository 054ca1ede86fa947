"""Fixtures of the estimators tests: a tiny dog model trained on procedural gaits (seconds). The thread
pinning of every test is tests/conftest.py's."""

from __future__ import annotations

import shutil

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


@pytest.fixture(scope="session")
def tiny_encoded(tiny_model, tmp_path_factory):
    """A function ``folder -> (path, model)``: a copy of the tiny model with a small dog encoder (200 + 20 steps,
    trained once per session) saved in ``folder`` and loaded back, for the modules that add networks to it."""
    from estimators.dog_encoder import train_dog_encoder

    src = tmp_path_factory.mktemp("encoded") / "encoded.safetensors"
    tiny_model.save(src)
    dm = DogModel.load(src)
    train_dog_encoder(dm, hidden=(64, 64), draws=2, steps=200, batch=64, tune_steps=20, tune_batch=32, seed=0)
    dm.save(src)

    def copy(folder):
        path = folder / "model.safetensors"
        shutil.copyfile(src, path)
        return path, DogModel.load(path)

    return copy


@pytest.fixture(scope="session")
def clip_sim(tiny_model, gait_clips):
    """A held-out gait clip through the sequence protocol at its own 20 fps (a leg hidden for 0.3-1.5 s)."""
    from estimators.evaluate_sequence import SequenceProtocol, simulate_sequence
    from estimators.simulate import point_parts

    sk = tiny_model.skeleton
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    truth = gait_clips[4].positions(include_end_sites=True)
    return simulate_sequence(truth, pp, SequenceProtocol(fps=20.0, occlusion_fraction=0.5), seed=3)
