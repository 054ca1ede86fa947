"""``hgplvm frontend`` options: parse-time checks, ``predict --intrinsics`` over the input's camera, and
what a resumed ``train`` takes from its checkpoint (architecture, optimiser, learning rate)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.cli import main as cli_main
from estimators.frontend.checkpoint import read_checkpoint, read_settings
from estimators.frontend.cli import main
from estimators.frontend.synthetic import SyntheticRGBD
from estimators.frontend.train import FrontendTrainer, TrainConfig
from tests.conftest import require_data

from .test_protocol import toy_pool
from .test_train_cli import NET

PREDICT = ["predict", "--checkpoint", "c.safetensors", "--input", "i.npz", "--output", "o.npz"]
TRAIN = ["train", "--data", "clips", "--out", "c.safetensors"]


@pytest.mark.parametrize("argv, option", [
    ([*TRAIN, "--heatmap-weight", "-5"], "--heatmap-weight"),
    ([*TRAIN, "--lr", "inf"], "--lr"),
    ([*TRAIN, "--lr", "0"], "--lr"),
    ([*TRAIN, "--threads", "0"], "--threads"),
    ([*TRAIN, "--width", "0"], "--width"),
    ([*TRAIN, "--batch-size", "0"], "--batch-size"),
    ([*PREDICT, "--batch-size", "-1"], "--batch-size"),
    ([*PREDICT, "--batch-size", "0"], "--batch-size"),
    ([*PREDICT, "--threads", "-1"], "--threads"),
    (["evaluate", "--checkpoint", "c", "--data", "d", "--batch-size", "0"], "--batch-size"),
    (["render", "--data", "d", "--out", "o.npz", "--frame-step", "0"], "--frame-step"),
])
def test_bad_values_are_refused_while_parsing_naming_the_option(argv, option, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert f"argument {option}" in capsys.readouterr().err


@pytest.fixture(scope="module")
def toy_checkpoint_and_images(tmp_path_factory):
    """An untrained toy checkpoint and one render of its data, with the render's camera in the file."""
    tmp = tmp_path_factory.mktemp("predict")
    data = SyntheticRGBD(toy_pool())
    ck = tmp / "toy.safetensors"
    FrontendTrainer(data, TrainConfig(steps=1, batch_size=1, validate_every=0), network=NET, checkpoint=ck,
                    device="cpu").save()
    frames = data.render(pose_index=[0], seed=1)
    c = data.camera
    images = tmp / "images.npz"
    np.savez(images, rgbd=frames.rgbd, mask=frames.mask,
             camera=np.array([c.fx, c.fy, c.cx, c.cy, c.width, c.height], dtype=np.float64))
    return ck, images, c


def test_predict_intrinsics_override_the_inputs_camera(toy_checkpoint_and_images, tmp_path, capsys):
    ck, images, c = toy_checkpoint_and_images
    base = ["predict", "--checkpoint", str(ck), "--input", str(images), "--no-progress"]
    assert main([*base, "--output", str(tmp_path / "file.npz")]) == 0
    other = [str(v) for v in (2 * c.fx, 2 * c.fy, c.cx, c.cy, c.width, c.height)]
    capsys.readouterr()
    assert main([*base, "--output", str(tmp_path / "flag.npz"), "--intrinsics", *other]) == 0
    with np.load(tmp_path / "file.npz") as f, np.load(tmp_path / "flag.npz") as g:
        assert not np.allclose(f["joints"], g["joints"])      # the flag's camera was used
    assert "--intrinsics" in capsys.readouterr().err          # and a note says it overrode the file's
    # intrinsics of another image size than the input's: refused (they are used, not ignored)
    assert main([*base, "--output", str(tmp_path / "bad.npz"), "--intrinsics", "300", "300", "128", "106",
                 "256", "212"]) == 2
    assert "camera's image is 212 x 256" in capsys.readouterr().err


def test_predict_help_says_intrinsics_override_the_file(capsys):
    with pytest.raises(SystemExit):
        cli_main(["frontend", "predict", "--help"])
    assert "override the input's camera" in " ".join(capsys.readouterr().out.split())


def _lr(path):
    _, opt = read_settings(path)
    return opt["param_groups"][0]["lr"], read_checkpoint(path).extra["train_config"]["lr"]


def test_resumed_train_keeps_the_checkpoints_settings_and_applies_a_given_lr(tmp_path, capsys):
    clip = str(require_data("mann-dog", "test") / "D1_001_KAN01_001.bvh")
    ck = tmp_path / "net.safetensors"
    small = ["--data", clip, "--out", str(ck), "--batch-size", "1", "--frame-step", "300", "--validate-every", "0",
             "--no-progress"]
    assert main(["train", *small, "--steps", "1", "--stacks", "1", "--width", "16", "--depth", "2",
                 "--optimiser", "adam", "--lr", "5e-4"]) == 0
    # resumed without the options: the checkpoint's architecture, optimiser and learning rate
    assert main(["train", *small, "--steps", "2"]) == 0
    assert _lr(ck) == (5e-4, 5e-4)
    config, opt = read_settings(ck)
    assert (config["num_stacks"], config["width"], config["depth"], opt["type"]) == (1, 16, 2, "Adam")
    # a given --lr replaces the checkpoint's, and train_config says so
    assert main(["train", *small, "--steps", "3", "--lr", "1e-3"]) == 0
    assert _lr(ck) == (1e-3, 1e-3)
    capsys.readouterr()
    # an architecture option (or optimiser) other than the checkpoint's: an error naming it and both values
    for option, value, stored in (("--width", "32", "16"), ("--stacks", "2", "1"), ("--optimiser", "rmsprop", "adam")):
        assert main(["train", *small, "--steps", "4", option, value]) == 2
        err = capsys.readouterr().err
        assert f"{option} {value}" in err and f"has {option} {stored}" in err, err
    assert read_checkpoint(ck).step == 3
    # the same values as the checkpoint's are fine
    assert main(["train", *small, "--steps", "4", "--width", "16", "--optimiser", "adam"]) == 0
