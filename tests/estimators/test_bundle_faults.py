"""A dog model bundle that was corrupted or crafted is refused with a library error (issue #19)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from estimators.dog import DogModel, ModelBundleError
from hgplvm import ModelFileError, ModelFileWarning
from hgplvm.io import digest


def _split(path):
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), data[8 + n:]


def _write(out, header, body):
    text = json.dumps(header).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    out.write_bytes(struct.pack("<Q", len(text)) + text + body)
    return out


def _rebundle(path, out, change, resign=True):
    """``path`` with its bundle config changed by ``change(cfg)``; ``resign`` recomputes its checksum."""
    from safetensors.torch import load_file

    header, body = _split(path)
    cfg = json.loads(header["__metadata__"]["estimators"])
    change(cfg)
    if resign and "checksum" in cfg:
        cfg["checksum"] = digest(cfg, load_file(str(path)))
    header["__metadata__"]["estimators"] = json.dumps(cfg)
    return _write(out, header, body)


@pytest.fixture(scope="module")
def bundle(tiny_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("bundle") / "dog.safetensors"
    tiny_model.save(path)
    return path


def test_flipped_bits_are_refused(bundle, tmp_path):
    header, body = _split(bundle)
    head = len(bundle.read_bytes()) - len(body)
    rng = np.random.default_rng(1)
    for _ in range(10):
        data = bytearray(bundle.read_bytes())
        data[head + int(rng.integers(len(body)))] ^= 1 << int(rng.integers(8))
        (tmp_path / "f.safetensors").write_bytes(bytes(data))
        with pytest.raises((ModelBundleError, ModelFileError), match="checksum mismatch"):
            DogModel.load(tmp_path / "f.safetensors")


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda c: c["layout"].update(parts=list(c["layout"]["parts"])), "corrupt skeleton/layout"),
        (lambda c: c["layout"].update(modelled=c["layout"]["modelled"][:3]), "corrupt skeleton/layout"),
        (lambda c: c["layout"]["skeleton"].update(parents="x"), "corrupt skeleton/layout"),
        (lambda c: c["layout"].pop("representation"), "corrupt skeleton/layout"),
        (lambda c: c.update(kind="gpdm"), "kind"),
        (lambda c: c.update(version=2), "version"),
        (lambda c: c.update(info=[1]), "corrupt"),
    ],
)
def test_crafted_layouts_are_refused(bundle, tmp_path, change, match):
    bad = _rebundle(bundle, tmp_path / "c.safetensors", change)
    with pytest.raises(ModelBundleError, match=match):
        DogModel.load(bad)


def test_a_changed_layout_without_a_new_checksum_is_refused(bundle, tmp_path):
    def nudge(c):
        c["layout"]["skeleton"]["offsets"][1][0] += 1e-3

    with pytest.raises(ModelBundleError, match="checksum mismatch"):
        DogModel.load(_rebundle(bundle, tmp_path / "n.safetensors", nudge, resign=False))


def test_old_bundles_without_a_checksum_load_with_a_warning(bundle, tmp_path):
    old = _rebundle(bundle, tmp_path / "old.safetensors", lambda c: c.pop("checksum"), resign=False)
    with pytest.warns(ModelFileWarning, match="bundle has no checksum"):
        back = DogModel.load(old)
    assert back.kind == "hgplvm"


@pytest.mark.parametrize(
    "kwargs, match",
    [({"hypotheses": 0}, "hypotheses"), ({"fine_iter": -1}, "fine_iter"), ({"smoothness": float("nan")}, "smoothness"),
     ({"variance_floor": -1.0}, "variance_floor"), ({"sigma": float("nan")}, "sigma"), ({"history": 0}, "history"),
     ({"prior_weight": float("inf")}, "prior_weight")],
)
def test_bad_fit_options_are_refused(tiny_model, kwargs, match):
    from estimators.fitting import fit_to_joints

    X = np.zeros((1, tiny_model.skeleton.num_joints, 3))
    with pytest.raises(ValueError, match=match):
        fit_to_joints(tiny_model, X, **kwargs)


def test_complex_or_boolean_joints_are_refused(tiny_model):
    from estimators.fitting import fit_to_joints

    X = np.zeros((1, tiny_model.skeleton.num_joints, 3))
    with pytest.raises(ValueError, match="real numbers"):
        fit_to_joints(tiny_model, X.astype(complex))
    with pytest.raises(ValueError, match="real numbers"):
        fit_to_joints(tiny_model, X > 0)


def test_a_dog_whose_tail_never_moves_trains_saves_and_loads(gait_clips, tmp_path):
    import dataclasses

    from estimators.dog import train_dog_model
    from hgplvm import TrainingWarning

    sk = gait_clips[0].skeleton
    tail = [j for j, n in enumerate(sk.names) if "tail" in n.lower()]
    assert tail, sk.names
    frozen = []
    held = gait_clips[0].rotations[0, tail]  # one tail pose, held in every frame of every clip
    for m in gait_clips[:4]:
        rot = m.rotations.copy()
        rot[:, tail] = held
        frozen.append(dataclasses.replace(m, rotations=rot))
    with pytest.warns(TrainingWarning, match="never move"):
        model = train_dog_model(frozen, num_frames=40, max_iter=3, latent_dims=2, seed=0)
    model.save(tmp_path / "frozen.safetensors")
    back = DogModel.load(tmp_path / "frozen.safetensors")
    for k, v in model.prior.state_dict().items():
        assert torch.equal(back.prior.state_dict()[k], v), k
