"""The amortised-inference encoder (hgplvm.encoder): shapes and masks, the projection start, saving."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, ModelFileError
from hgplvm.encoder import LatentEncoder, get_encoder, leaf_masks, train_target_encoder

from .helpers import toy_data, toy_tree


@pytest.fixture(scope="module")
def toy_model():
    model = HGPLVM(toy_tree(), toy_data(60), seed=0)
    model.fit(max_iter=40)
    return model


@pytest.fixture(scope="module")
def toy_encoded(toy_model):
    enc, rec = train_target_encoder(toy_model, steps=800, batch=128, hidden=(64, 64), seed=0, noise=0.05,
                                    drop=0.2)
    return toy_model, enc, rec


def test_encoder_shapes_and_masked_values_are_ignored():
    enc = LatentEncoder(5, [("a", 2), ("b", 3)], hidden=(8,))
    x = torch.randn(4, 5)
    m = torch.tensor([[True] * 5, [False, True, True, True, True], [True] * 5, [False] * 4 + [True]])
    out = enc(x, m)
    assert list(out) == ["a", "b"] and out["a"].shape == (4, 2) and out["b"].shape == (4, 3)
    x2 = x.clone()
    x2[~m] = float("nan")  # unobserved values may be anything, NaN included
    out2 = enc(x2, m)
    for k in out:
        assert torch.allclose(out[k], out2[k]) and torch.isfinite(out2[k]).all()
    changed = enc(torch.where(m, x, x + 5.0), m)
    assert torch.allclose(changed["a"], out["a"])
    with pytest.raises(ValueError, match=r"\(B, 5\)"):
        enc(torch.randn(4, 6), torch.ones(4, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match="boolean"):
        enc(x, m.float())


def test_leaf_masks_drop_whole_leaves_and_keep_one(toy_model):
    m = leaf_masks(toy_model, np.random.default_rng(0), 500, 0.9)
    for leaf in toy_model.spec.leaves:
        cols = toy_model.leaf_columns(leaf)
        block = m[:, cols]
        assert (block.all(1) | ~block.any(1)).all()  # a leaf is all in or all out
    assert m.any(1).all()


def test_encoder_start_reaches_the_multistart_optimum(toy_encoded):
    model, enc, _ = toy_encoded
    Y = toy_data(60, seed=1)[::3]
    mask = np.ones_like(Y, dtype=bool)
    mask[::2, :3] = False  # the first part missing in every other row
    ms = model.project(Y, mask, starts=4, max_iter=100)
    en = model.project(Y, mask, init="encoder", max_iter=100)
    same = (en.log_prob - ms.log_prob).abs() <= 1e-3 * (1 + ms.log_prob.abs())
    # one start from the encoder finds the optimum of four nearest-frame starts on nearly every row
    # (the toy data loop twice round one phase: the odd row lands in the neighbouring basin)
    assert same.float().mean() >= 0.85, (en.log_prob - ms.log_prob)
    # the encoder alone is a usable answer: far better than the data mean on the observed columns
    raw = model.project(Y, mask, init="encoder", refine=0)
    obs = torch.as_tensor(mask)
    Yt = torch.as_tensor(Y)
    err = ((raw.mean - Yt)[obs] ** 2).mean()
    base = ((model.Y_mean - Yt)[obs] ** 2).mean()
    assert err < 0.3 * base
    assert (raw.log_prob <= en.log_prob + 1e-6).all()


def test_save_load_round_trip_keeps_the_encoder(toy_encoded, tmp_path):
    model, enc, _ = toy_encoded
    path = tmp_path / "m.safetensors"
    model.save(path)
    back = HGPLVM.load(path)
    enc2 = get_encoder(back)
    assert enc2 is not None and enc2.config() == enc.config()
    x = torch.as_tensor(toy_data(10, seed=2), dtype=torch.float32)
    m = torch.ones_like(x, dtype=torch.bool)
    for k, v in enc(x, m).items():
        assert torch.equal(v, enc2(x, m)[k])
    a = model.project(toy_data(10, seed=2), init="encoder", refine=5)
    b = back.project(toy_data(10, seed=2), init="encoder", refine=5)
    assert torch.allclose(a.log_prob, b.log_prob)


def test_model_without_encoder_loads_projects_and_says_what_is_missing(tmp_path):
    model = HGPLVM(toy_tree(), toy_data(30), seed=0)
    model.fit(max_iter=5)
    path = tmp_path / "plain.safetensors"
    model.save(path)
    back = HGPLVM.load(path)
    assert get_encoder(back) is None
    assert back.project(toy_data(5, seed=3), max_iter=5).log_prob.shape == (5,)
    with pytest.raises(ValueError, match="needs a model with an encoder"):
        back.project(toy_data(5, seed=3), init="encoder")
    with pytest.raises(ValueError, match="refine"):
        back.project(toy_data(5, seed=3), refine=3)


def test_corrupt_encoder_tensors_are_a_model_file_error(toy_encoded, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    model, _, _ = toy_encoded
    path = tmp_path / "m.safetensors"
    model.save(path)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    key = next(k for k in tensors if k.startswith("encoder.targets.net"))
    tensors[key] = tensors[key][:1].contiguous()
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(ModelFileError, match="checksum mismatch"):  # the checksum covers the encoder
        HGPLVM.load(path)
    # a consistent file whose encoder config does not match its tensors names the encoder
    cfg = json.loads(meta["hgplvm.encoders"])
    cfg["targets"]["hidden"] = [32]
    model.save(path)
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    meta["hgplvm.encoders"] = json.dumps(cfg)
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(ModelFileError, match="encoder 'targets'"):
        HGPLVM.load(path)
