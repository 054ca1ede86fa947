from __future__ import annotations

import json
import math
import os
import struct

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, ModelFileError, TreeSpec
from hgplvm.io import digest

from .helpers import toy_data, toy_tree


def load_tensors(path):
    from safetensors.torch import load_file

    return load_file(str(path))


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
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        HGPLVM.load(lying)
    # the same lie with a matching checksum (a crafted file): the shapes give it away
    cfg["checksum"] = digest(cfg, load_tensors(lying))
    header["__metadata__"]["hgplvm"] = json.dumps(cfg)
    new_header = json.dumps(header).encode()
    new_header += b" " * ((8 - len(new_header) % 8) % 8)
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


# ---------------------------------------------------------------------------------------------- hostile files
def split(path):
    """(safetensors header dict, tensor data bytes) of a file."""
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), data[8 + n:]


def rewrite(path, out, *, config=None, header=None, resign=True, raw_config=None):
    """Write ``out``: ``path`` with its hgplvm config changed by ``config(cfg)`` (and the safetensors header
    by ``header(h)``); ``resign`` recomputes the checksum, as a crafted file would."""
    h, body = split(path)
    cfg = json.loads(h["__metadata__"]["hgplvm"])
    if config is not None:
        config(cfg)
    if header is not None:
        header(h)
    if resign and "checksum" in cfg:
        tmp = out.with_suffix(".unsigned")
        _write(tmp, h, body, json.dumps(cfg))
        cfg["checksum"] = digest(cfg, load_tensors(tmp))
        tmp.unlink()
    _write(out, h, body, raw_config if raw_config is not None else json.dumps(cfg))
    return out


def _write(out, h, body, cfg_text):
    h = dict(h)
    h["__metadata__"] = {**h["__metadata__"], "hgplvm": cfg_text}
    text = json.dumps(h).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    out.write_bytes(struct.pack("<Q", len(text)) + text + body)


@pytest.fixture(scope="module")
def saved(tmp_path_factory, trained):
    path = tmp_path_factory.mktemp("io") / "m.safetensors"
    trained.save(path)
    return path


def test_a_flipped_bit_anywhere_in_the_data_is_refused(tmp_path, saved, trained):
    h, body = split(saved)
    head_len = len(saved.read_bytes()) - len(body)
    rng = np.random.default_rng(0)
    for k in range(20):
        data = bytearray(saved.read_bytes())
        pos = head_len + int(rng.integers(len(body)))
        data[pos] ^= 1 << int(rng.integers(8))
        bad = tmp_path / f"flip{k}.safetensors"
        bad.write_bytes(bytes(data))
        with pytest.raises(ModelFileError, match="checksum mismatch"):
            HGPLVM.load(bad)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: c["options"].update(init="pca"), "unknown model options"),
        (lambda c: c["options"].update(noise_floor="abc"), "noise_floor"),
        (lambda c: c["options"].update(noise_floor=-1e-3), "noise_floor"),
        (lambda c: c["options"].update(lengthscale_floor=-0.5), "lengthscale_floor"),
        (lambda c: c["options"]["lengthscale_prior"].pop("rate"), "lengthscale_prior"),
        (lambda c: c["options"]["lengthscale_prior"].update(rate=float("inf")), "rate"),
        (lambda c: c["options"].update(time_noise=float("nan")), "time_noise"),
        (lambda c: c.update(num_frames=float("inf")), "num_frames"),
        (lambda c: c.update(num_frames=True), "num_frames"),
        (lambda c: c.update(num_columns=-7), "num_columns"),
        (lambda c: c.update(dtype="int8"), "dtype"),
        (lambda c: c.update(has_times="yes"), "has_times"),
        (lambda c: c.update(spec=[1, 2]), "spec"),
        (lambda c: c.update(options=[]), "options"),
        (lambda c: c.update(extra=1), "unknown config keys"),
        (lambda c: c.pop("spec"), "lacks"),
        (lambda c: c["spec"]["nodes"][0].update(columns=[[0, 10**12]]), "out of range|exceeds"),
        (lambda c: c["spec"]["nodes"][0].update(latent_dim=0), "latent_dim"),
        (lambda c: c["spec"]["nodes"][2].update(children=5), "children"),
        (lambda c: c.update(checksum="md5:0"), "checksum"),
    ],
)
def test_crafted_configs_are_refused_naming_the_field(tmp_path, saved, change, message):
    bad = rewrite(saved, tmp_path / "bad.safetensors", config=change, resign=message != "checksum")
    with pytest.raises(ModelFileError, match=message):
        HGPLVM.load(bad)


def test_crafted_tensors_and_headers_are_refused(tmp_path, saved):
    # a relabelled dtype (F64 -> I64: same bytes) with a matching checksum
    def relabel(h):
        h["Yn"]["dtype"] = "I64"

    with pytest.raises(ModelFileError, match="checksum mismatch"):
        HGPLVM.load(rewrite(saved, tmp_path / "a.safetensors", header=relabel, resign=False))
    with pytest.raises(ModelFileError, match="'Yn' has dtype"):
        HGPLVM.load(rewrite(saved, tmp_path / "b.safetensors", header=relabel))
    # deep JSON, a huge integer, a config that is not an object
    for k, raw in enumerate(["[" * 100_000 + "]" * 100_000, '{"format": "hgplvm", "version": 1' + "0" * 5000 + "}",
                             '"hgplvm"', "{"]):
        with pytest.raises(ModelFileError):
            HGPLVM.load(rewrite(saved, tmp_path / f"c{k}.safetensors", raw_config=raw))


def test_constraint_bounds_and_prior_rates_must_match_the_options(tmp_path, trained):
    from safetensors.torch import save_file

    path = tmp_path / "m.safetensors"
    trained.save(path)
    h, _ = split(path)
    cfg = json.loads(h["__metadata__"]["hgplvm"])
    for key, value in [("nodes.root.kernel.base_kernel.lengthscale_prior.rate", float("nan")),
                       ("nodes.root.kernel.base_kernel.raw_lengthscale_constraint.lower_bound", 0.5),
                       ("nodes.root.raw_noise_constraint.lower_bound", float("-inf"))]:
        tensors = load_tensors(path)
        tensors[key] = torch.full_like(tensors[key], value)
        cfg["checksum"] = digest(cfg, tensors)
        bad = tmp_path / "bad.safetensors"
        save_file(tensors, str(bad), metadata={"hgplvm": json.dumps(cfg)})
        with pytest.raises(ModelFileError, match=key.replace(".", r"\.")):
            HGPLVM.load(bad)


@pytest.mark.filterwarnings("ignore::hgplvm.ModelFileWarning")
def test_files_without_a_checksum_load_with_a_warning(tmp_path, saved, trained):
    from hgplvm import ModelFileWarning

    old = rewrite(saved, tmp_path / "old.safetensors", config=lambda c: c.pop("checksum"), resign=False)
    with pytest.warns(ModelFileWarning, match="no checksum"):
        loaded = HGPLVM.load(old)
    assert torch.equal(loaded.nodes["root"].Z, trained.nodes["root"].Z)
    with pytest.raises(ModelFileError, match="no checksum"):
        HGPLVM.load(old, require_checksum=True)
    # the schema checks still apply to such a file
    with pytest.raises(ModelFileError, match="noise_floor"):
        HGPLVM.load(rewrite(saved, tmp_path / "old2.safetensors",
                            config=lambda c: (c.pop("checksum"), c["options"].update(noise_floor=0))))


def test_save_refuses_a_model_that_could_not_be_loaded(tmp_path):
    model = HGPLVM(toy_tree(), toy_data(20))
    with torch.no_grad():
        model.nodes["upper"].kernel.raw_outputscale.fill_(-math.inf)
    with pytest.raises(ValueError, match="raw_outputscale"):
        model.save(tmp_path / "m.safetensors")
    assert not list(tmp_path.iterdir())


def test_an_interrupt_inside_the_writer_leaves_the_old_file_and_no_temporary(tmp_path, trained, monkeypatch):
    path = tmp_path / "m.safetensors"
    trained.save(path)
    before = path.read_bytes()
    import safetensors.torch

    real = safetensors.torch.save_file

    def interrupted(tensors, filename, metadata=None):
        real(tensors, filename, metadata=metadata)  # half the work done, then Ctrl-C as a raised exception
        raise KeyboardInterrupt

    monkeypatch.setattr(safetensors.torch, "save_file", interrupted)
    with pytest.raises(KeyboardInterrupt):
        trained.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.safetensors"]


def test_a_sigint_during_the_save_is_deferred_until_the_new_file_is_complete(tmp_path, trained, monkeypatch):
    import signal

    path = tmp_path / "m.safetensors"
    path.write_bytes(b"old")
    import safetensors.torch

    real = safetensors.torch.save_file
    seen = {}

    def signalled(tensors, filename, metadata=None):
        # a real SIGINT arrives while the file is being written, and the tensors are copies, not the live ones
        seen["copies"] = all(t.data_ptr() != trained.state_dict()[k].data_ptr() for k, t in tensors.items()
                             if k in trained.state_dict())
        os.kill(os.getpid(), signal.SIGINT)
        real(tensors, filename, metadata=metadata)

    monkeypatch.setattr(safetensors.torch, "save_file", signalled)
    # Python's own handler for this test: an earlier test's library may have left another one in place (the
    # browser test's Dash app installs a stream-shutdown wrapper), which need not raise KeyboardInterrupt
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    handler = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(KeyboardInterrupt):
            trained.save(path)
        assert signal.getsignal(signal.SIGINT) is handler  # the writer put back what it found
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen["copies"]
    loaded = HGPLVM.load(path)  # the new file, complete
    assert torch.equal(loaded.nodes["root"].X, trained.nodes["root"].X)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.safetensors"]


def test_a_killed_writers_temporary_file_is_removed_by_the_next_save(tmp_path, trained):
    import subprocess
    import sys

    from hgplvm.atomic import stale_temporaries

    path = tmp_path / "m.safetensors"
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(proc.stdout)  # a process id that has exited
    killed = tmp_path / f".m.safetensors.{dead}.abcd1234.tmp"  # what a SIGKILLed save leaves
    killed.write_bytes(b"half")
    older = tmp_path / "m.safetensors.k3j_x9qa.tmp"  # the namings before (no process id)
    older.write_bytes(b"half")
    older2 = tmp_path / ".m.safetensors.k3j_x9qb.tmp"
    older2.write_bytes(b"half")
    users = tmp_path / ".m.safetensors.backup12.old"  # not a temporary name: left alone
    users.write_bytes(b"mine")
    alive = tmp_path / f".m.safetensors.{os.getppid()}.zzzz.tmp"  # a writer still running: left alone
    alive.write_bytes(b"busy")
    other = tmp_path / f".other.safetensors.{dead}.abcd1234.tmp"  # another target's: left alone
    other.write_bytes(b"x")
    assert set(stale_temporaries(path)) == {killed, older, older2}
    trained.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["m.safetensors", alive.name, other.name,
                                                                 users.name])


def test_a_second_sigint_stops_the_write_at_once_and_leaves_no_temporary(tmp_path):
    import signal

    from hgplvm.atomic import atomic_write

    path = tmp_path / "f.txt"
    path.write_text("old")
    with pytest.raises(KeyboardInterrupt), atomic_write(path) as tmp:
        tmp.write_text("half")
        os.kill(os.getpid(), signal.SIGINT)  # deferred
        tmp.write_text("more")  # still running
        os.kill(os.getpid(), signal.SIGINT)  # the second one stops it here
        tmp.write_text("never")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]
