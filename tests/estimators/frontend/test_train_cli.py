"""Training loop (checkpoints, exact resume) and the frontend command line."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from estimators.frontend.cli import add_frontend_commands, main
from estimators.frontend.hourglass import HourglassConfig, StackedHourglass
from estimators.frontend.protocol import HourglassFrontend
from estimators.frontend.synthetic import SyntheticRGBD
from estimators.frontend.train import (
    FrontendTrainer,
    TrainConfig,
    load_checkpoint,
    resolve_device,
    save_checkpoint,
)
from tests.conftest import require_data

from .test_protocol import toy_pool

NET = HourglassConfig(num_stacks=1, depth=2, width=16)


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    net = StackedHourglass(HourglassConfig(num_joints=3, num_stacks=2, depth=2, width=16)).eval()
    opt = torch.optim.RMSprop(net.parameters(), lr=1e-3)
    x = torch.rand(1, 4, 256, 256)
    net.train()
    sum(o.sum() for o in net(x)).backward()
    opt.step()
    net.eval()
    path = tmp_path / "net.safetensors"
    save_checkpoint(path, net, opt, step=7, extra={"joint_names": ["a", "b", "c"]})
    ck = load_checkpoint(path)
    assert ck.step == 7 and ck.extra["joint_names"] == ["a", "b", "c"]
    with torch.no_grad():
        assert torch.equal(ck.model.eval()(x)[-1], net(x)[-1])
    opt2 = torch.optim.RMSprop(ck.model.parameters(), lr=1e-3)
    opt2.load_state_dict({"state": ck.optimiser_state["state"], "param_groups": ck.optimiser_state["param_groups"]})
    a, b = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert all(torch.equal(a[k]["square_avg"], b[k]["square_avg"]) for k in a)
    assert not list(tmp_path.glob("*.tmp"))
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a safetensors"):
        load_checkpoint(tmp_path / "junk.safetensors")
    with pytest.raises(ValueError, match="no file"):
        load_checkpoint(tmp_path / "missing.safetensors")


def test_resumed_training_equals_uninterrupted_training(tmp_path):
    data = SyntheticRGBD(toy_pool())
    straight = FrontendTrainer(data, TrainConfig(steps=4, batch_size=2, optimiser="adam", lr=1e-3, validate_every=0),
                               network=NET, device="cpu")
    losses = [s.loss for s in straight.iter_train()]
    assert len(losses) == 4 and np.isfinite(losses).all()
    path = tmp_path / "ck.safetensors"
    first = FrontendTrainer(data, TrainConfig(steps=2, batch_size=2, optimiser="adam", lr=1e-3, validate_every=0),
                            network=NET, checkpoint=path, device="cpu")
    first.run(progress=False)
    second = FrontendTrainer(data, TrainConfig(steps=4, batch_size=2, optimiser="adam", lr=1e-3, validate_every=0),
                             network=NET, checkpoint=path, device="cpu")
    assert second.step == 2
    resumed = [s.loss for s in second.iter_train()]
    assert np.allclose(resumed, losses[2:], rtol=1e-5)
    for (k, a), b in zip(straight.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        assert torch.allclose(a.float(), b.float(), atol=1e-6), k
    assert load_checkpoint(path).step == 4
    front = HourglassFrontend.from_checkpoint(path)
    assert front.joint_names == data.label_names


def test_config_errors_and_device():
    with pytest.raises(ValueError, match="optimiser"):
        TrainConfig(optimiser="sgd")
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=0.0)
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_cli_train_render_predict(tmp_path, capsys):
    clip = str(require_data("mann-dog", "test") / "D1_001_KAN01_001.bvh")
    ck = tmp_path / "net.safetensors"
    common = ["--no-progress"]
    assert main(["train", "--data", clip, "--out", str(ck), "--steps", "2", "--batch-size", "2", "--stacks", "1",
                 "--width", "16", "--depth", "2", "--frame-step", "300", "--validate-every", "0", *common]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == 2
    images = tmp_path / "images.npz"
    assert main(["frontend", "render", "--data", clip, "--out", str(images), "--frame-step", "600", *common]) == 0
    capsys.readouterr()
    out = tmp_path / "joints.npz"
    assert main(["predict", "--checkpoint", str(ck), "--input", str(images), "--output", str(out), *common]) == 0
    with np.load(out) as f, np.load(images) as g:
        assert f["joints"].shape == g["joints"].shape and f["confidence"].shape == g["joints"].shape[:2]
        assert len(f["joint_names"]) == 27
    assert main(["predict", "--checkpoint", str(tmp_path / "none.safetensors"), "--input", str(images),
                 "--output", str(out), *common]) == 2


def test_add_frontend_commands_wires_into_a_parser():
    parser = argparse.ArgumentParser(prog="hgplvm")
    add_frontend_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["frontend", "predict", "--checkpoint", "a", "--input", "b", "--output", "c"])
    assert args.frontend_command == "predict" and callable(args.frontend_func)
