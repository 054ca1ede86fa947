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
    # the same optimum: within 0.5 nats (100 iterations leave a row of one basin up to 0.1 apart)
    same = (en.log_prob - ms.log_prob).abs() <= 0.5 + 1e-3 * ms.log_prob.abs()
    # one start from the encoder finds the optimum of four nearest-frame starts on nearly every row
    # (the toy data loop twice round one phase: the odd row lands in the neighbouring basin). With the
    # encoder's seed now covering its initial weights: 17-19 of the 20 rows for seeds 0-7 (16-18 at 1e-3).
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


def test_pickle_and_deepcopy_carry_the_encoder(toy_encoded):
    """A model shipped to a worker (pickled, as Dask and the batch harness do) or deep-copied keeps its
    encoders: they live beside the model, not in its state_dict (this lost them before session 15)."""
    import copy
    import pickle

    model, enc, _ = toy_encoded
    x = torch.as_tensor(toy_data(10, seed=2), dtype=torch.float32)
    m = torch.ones_like(x, dtype=torch.bool)
    for back in (pickle.loads(pickle.dumps(model)), copy.deepcopy(model)):
        enc2 = get_encoder(back)
        assert enc2 is not None and enc2 is not enc and enc2.config() == enc.config()
        for k, v in enc(x, m).items():
            assert torch.equal(v, enc2(x, m)[k])
    plain = HGPLVM(toy_tree(), toy_data(20), seed=0)
    assert get_encoder(pickle.loads(pickle.dumps(plain))) is None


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


def test_heads_shapes_round_trip_and_errors(tmp_path):
    enc = LatentEncoder(5, [("a", 2), ("b", 3)], hidden=(8,), heads=3)
    x, m = torch.randn(4, 5), torch.ones(4, 5, dtype=torch.bool)
    h = enc.forward_heads(x, m)
    assert h.shape == (4, 3, 5)
    assert torch.equal(enc.forward_flat(x, m), h[:, 0])  # forward / forward_flat: the first head
    assert enc(x, m)["b"].shape == (4, 3)
    back = LatentEncoder.from_config(json.loads(json.dumps(enc.config())))
    back.load_state_dict(enc.state_dict())
    assert back.heads == 3 and torch.equal(back.forward_heads(x, m), h)
    one = LatentEncoder(5, [("a", 2)], hidden=(8,))
    assert "heads" not in one.config() and LatentEncoder.from_config(one.config()).heads == 1  # old files
    with pytest.raises(ValueError, match="heads >= 1"):
        LatentEncoder(5, [("a", 2)], heads=0)


def test_min_over_heads_loss_is_the_nearest_heads_error():
    from hgplvm.encoder import latent_loss

    enc = LatentEncoder(2, [("a", 1), ("b", 1)], hidden=(8,), heads=2)
    x, m = torch.randn(3, 2), torch.ones(3, 2, dtype=torch.bool)
    with torch.no_grad():
        pred = enc.forward_heads(x, m)  # (3, 2, 2)
    z = pred[:, 1] + torch.tensor([0.1, -0.2])  # near the second head
    w = torch.tensor([1.0, 4.0])
    err = ((pred - z[:, None]) ** 2 * w).sum(-1)  # (3, heads)
    got = latent_loss(w)(enc, x, m, z)
    assert torch.allclose(got, err.min(1).values.mean())
    assert got <= 0.1**2 + 4 * 0.2**2 + 1e-6  # at most the second head's error
    assert torch.allclose(latent_loss(w)(enc, x, m, pred[:, 0]), torch.zeros(()))  # exactly a head: no loss


def test_train_encoder_uses_a_loss_hook_and_keeps_the_normalisation():
    from hgplvm.encoder import train_encoder

    enc = LatentEncoder(3, [("a", 2)], hidden=(16,))
    with torch.no_grad():
        enc.out_mean.fill_(5.0)
    calls = []

    def sample(rng, b):  # targets are not latents: (B, 1), what the hook compares with
        x = torch.as_tensor(rng.standard_normal((b, 3)), dtype=torch.float32)
        return x, torch.ones(b, 3, dtype=torch.bool), x.sum(1, keepdim=True)

    def hook(e, x, m, t):
        calls.append(x.shape[0])
        return ((e.forward_flat(x, m).sum(1, keepdim=True) - t) ** 2).mean()

    before = hook(enc, *sample(np.random.default_rng(1), 512)).item()
    rec = train_encoder(enc, sample, steps=300, batch=32, lr=1e-2, loss=hook, normalise=False, seed=0)
    assert calls[1:] == [32] * 300 and rec["loss"] < 0.2 * before
    assert torch.all(enc.out_mean == 5.0)  # normalise=False keeps the encoder's standardisation
    with pytest.raises(ValueError, match="target latents"):  # normalisation needs latent targets
        train_encoder(enc, sample, steps=1, batch=4)
    with pytest.raises(ValueError, match="scalar"):
        train_encoder(enc, sample, steps=1, batch=4, normalise=False, loss=lambda e, x, m, t: e.forward_flat(x, m))


def test_train_encoder_validate_seed_generator_and_weight_errors():
    """``validate=(function, every)`` records a history; a generator as ``seed`` draws the batches from it;
    bad validate tuples and latent weights of the wrong length are clear errors."""
    from hgplvm.encoder import LatentEncoder, latent_loss, train_encoder

    enc = LatentEncoder(3, [("a", 2)], (8,))

    def sample(rng, b):
        x = torch.as_tensor(rng.standard_normal((b, 3)), dtype=torch.float32)
        return x, torch.ones(b, 3, dtype=torch.bool), x[:, :2]

    rec = train_encoder(enc, sample, steps=6, batch=8, validate=(lambda e: 1.0, 2))
    assert [s for s, _ in rec["validation"]] == [2, 4, 6]
    g = np.random.default_rng(3)
    train_encoder(enc, sample, steps=2, batch=8, seed=g, normalise=False)
    assert g.bit_generator.state != np.random.default_rng(3).bit_generator.state  # drew from the caller's stream
    with pytest.raises(ValueError, match="validate must be"):
        train_encoder(enc, sample, steps=1, batch=4, validate=(lambda e: 1.0, 0))
    with pytest.raises(ValueError, match="3 weights for an encoder of 2 latents"):
        train_encoder(enc, sample, steps=1, batch=4, loss=latent_loss(torch.ones(3)))


def test_target_encoder_seed_covers_the_initial_weights(toy_model):
    """The same seed gives the same network whatever the global RNG did before (the test above depended on
    it: the weights were drawn before the seed was set)."""
    nets = []
    for state in (1, 2):
        torch.manual_seed(state)
        enc, _ = train_target_encoder(toy_model, steps=3, batch=16, hidden=(8,), seed=5, attach=False)
        nets.append(torch.cat([p.detach().flatten() for p in enc.parameters()]))
    assert torch.equal(nets[0], nets[1])
