"""train_dog_model: its TrainOptions object and its keywords are two spellings of one training."""

from __future__ import annotations

import pytest
import torch

from estimators.dog import TrainOptions, procedural_motions, train_dog_model


def test_options_object_trains_what_its_keywords_train():
    motions = procedural_motions(2, duration=0.5, seed=0)
    a = train_dog_model(motions, tree="flat", latent_dims=2, num_frames=24, max_iter=3, seed=1)
    b = train_dog_model(motions, TrainOptions(tree="flat", latent_dims=2, num_frames=24, max_iter=3, seed=1))
    c = train_dog_model(motions, TrainOptions(tree="flat", latent_dims=2, num_frames=24, max_iter=9), max_iter=3,
                        seed=1)  # keywords replace the object's fields
    sa, sb, sc = (m.prior.state_dict() for m in (a, b, c))
    assert sa.keys() == sb.keys() == sc.keys()
    assert all(torch.equal(sa[k], sb[k]) and torch.equal(sa[k], sc[k]) for k in sa)
    assert a.info["iterations"] == b.info["iterations"] == c.info["iterations"] == 3
    with pytest.raises(TypeError, match="unexpected keyword"):
        train_dog_model(motions, num_frame=24)
