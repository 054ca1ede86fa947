from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, ModelFileError, TreeSpec

from .helpers import toy_data, toy_tree


@pytest.fixture(scope="module")
def trained():
    model = HGPLVM(toy_tree(), toy_data(30), times=np.arange(30) / 30.0)
    model.fit(max_iter=10)
    return model


def test_save_load_round_trip(tmp_path, trained):
    path = tmp_path / "m.safetensors"
    trained.save(path)
    loaded = HGPLVM.load(path)
    assert loaded.spec == trained.spec
    assert loaded.options == trained.options
    for (k, a), (k2, b) in zip(trained.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2
        assert torch.equal(a, b), k
    assert float(loaded.log_joint().detach()) == float(trained.log_joint().detach())
    x = trained.nodes["root"].X.detach()[:4]
    assert torch.equal(loaded.decode(x).mean, trained.decode(x).mean)
    # the file carries no pickle: it is plain safetensors with a JSON header
    header_len = struct.unpack("<Q", path.read_bytes()[:8])[0]
    header = json.loads(path.read_bytes()[8:8 + header_len])
    assert json.loads(header["__metadata__"]["hgplvm"])["spec"] == trained.spec.to_dict()


def test_truncated_and_corrupt_files_are_refused(tmp_path, trained):
    path = tmp_path / "m.safetensors"
    trained.save(path)
    data = path.read_bytes()
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated.safetensors"):
        HGPLVM.load(bad)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(ModelFileError):
        HGPLVM.load(garbage)
    # a valid safetensors file whose header lies about the spec
    header_len = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + header_len])
    cfg = json.loads(header["__metadata__"]["hgplvm"])
    cfg["spec"]["nodes"][0]["latent_dim"] = 3
    header["__metadata__"]["hgplvm"] = json.dumps(cfg)
    new_header = json.dumps(header).encode()
    new_header += b" " * ((8 - len(new_header) % 8) % 8)
    lying = tmp_path / "lying.safetensors"
    lying.write_bytes(struct.pack("<Q", len(new_header)) + new_header + data[8 + header_len:])
    with pytest.raises(ModelFileError, match="shape"):
        HGPLVM.load(lying)
    cfg["version"] = 99
    header["__metadata__"]["hgplvm"] = json.dumps(cfg)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    newer = tmp_path / "newer.safetensors"
    newer.write_bytes(struct.pack("<Q", len(h)) + h + data[8 + header_len:])
    with pytest.raises(ModelFileError, match="version 99"):
        HGPLVM.load(newer)
    with pytest.raises(FileNotFoundError):
        HGPLVM.load(tmp_path / "absent.safetensors")


def test_failed_save_leaves_existing_file_untouched(tmp_path, trained, monkeypatch):
    path = tmp_path / "m.safetensors"
    trained.save(path)
    before = path.read_bytes()
    import safetensors.torch

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", boom)
    with pytest.raises(OSError, match="disk full"):
        trained.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.safetensors"]


def test_flat_model_round_trip(tmp_path):
    model = HGPLVM(TreeSpec.flat(7, 2), toy_data(20))
    model.save(tmp_path / "flat.safetensors")
    assert HGPLVM.load(tmp_path / "flat.safetensors").spec == model.spec
