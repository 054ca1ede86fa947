"""The ``hgplvm`` command line as a user meets it: help, version, argument checks before any work, output
paths checked before any work, one-line errors with exit status 2 (1 for the unexpected, 130 on Ctrl-C),
CSV/JSON joints, the frame rate carried to BVH, the training-time estimate, Ctrl-C saving the best state."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimators import cli
from estimators.cli import build_parser, main
from estimators.dog import DogModel
from estimators.joints_file import JointsFileError, read_joints
from skeleton import read_bvh, write_bvh

ROOT = Path(__file__).resolve().parents[2]


def _options(parser: argparse.ArgumentParser, path: str = "hgplvm"):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield from _options(sp, f"{path} {name}")
        elif not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            yield path, a


def test_every_option_has_help_and_defaults_are_shown(capsys):
    missing = [(p, a.option_strings or a.dest) for p, a in _options(build_parser()) if not (a.help or "").strip()]
    assert not missing
    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "bench/RESULTS.md) (default: 105)" in text and "(default: 2000)" in text


def test_version_and_all_commands_on_a_bad_command(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"hgplvm {version('hgplvm')}"
    with pytest.raises(SystemExit) as e:
        main(["trian"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    for command in ("train", "fit", "evaluate", "demo", "frontend", "sample"):
        assert f"'{command}'" in err


@pytest.mark.parametrize("argv, message", [
    (["train", "--out", "m.safetensors", "--latent-dims", "x"], "--latent-dims: must be an integer"),
    (["train", "--out", "m.safetensors", "--latent-dims", "root=0"], "--latent-dims: bad entry"),
    (["train", "--out", "m.safetensors", "--iters", "-1"], "--iters: must be an integer >= 0"),
    (["train", "--out", "m.safetensors", "--lengthscale-floor", "nan"], "--lengthscale-floor: must be a finite"),
    (["train", "--out", "m.safetensors", "--threads", "100000"], "--threads: must be an integer from 1"),
    (["train", "--out", "m.safetensors", "--tree", "{bad"], "--tree: not valid JSON"),
    (["train", "--out", "m.safetensors", "--options", "[1, 2]"], "--options: must be a JSON object"),
    (["train", "--out", "m.safetensors", "--options", "[" * 100000], "--options: not valid JSON"),
    (["fit", "--model", "m", "--joints", "j", "--out", "o", "--smoothness", "1e400"], "--smoothness: must be"),
    (["fit", "--model", "m", "--joints", "j", "--out", "o", "--smoothness", "1e300"], "--smoothness: must be at most"),
    (["train", "--out", "m.safetensors", "--lengthscale-floor", "1e300"], "--lengthscale-floor: must be at most"),
    (["fit", "--model", "m", "--joints", "j", "--out", "o", "--up", "0,0,0"], "--up: must be three"),
    (["fit", "--model", "m", "--joints", "j", "--out", "o", "--fps", "-3"], "--fps: must be a finite number > 0"),
    (["evaluate", "--model", "m", "--clips", "c", "--noise", "{x"], "--noise: not valid JSON"),
    (["evaluate", "--model", "m", "--clips", "c", "--seeds", "a"], "--seeds: expected integers"),
    (["evaluate", "--model", "m", "--clips", "c", "--seeds", "0,-1"], "--seeds: expected integers >= 0"),
    (["evaluate", "--model", "m", "--clips", "c", "--fit-options", '{"a": '], "--fit-options: not valid JSON"),
])
def test_bad_arguments_are_refused_while_parsing(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def _no_work(monkeypatch):
    """Any training or model loading fails the test: the refusal must come first."""
    import estimators.dog

    def boom(*a, **k):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(estimators.dog, "train_dog_model", boom)
    monkeypatch.setattr(estimators.dog, "read_motions", boom)
    monkeypatch.setattr(estimators.dog, "procedural_motions", boom)
    monkeypatch.setattr(estimators.dog.DogModel, "load", boom)


@pytest.mark.parametrize("argv, message", [
    (["train", "clips", "--gaits", "5"], "--gaits: not read"),
    (["train", "--every", "4", "--frames", "30"], "--frames (with --every"),
    (["train", "--tree", '{"nodes": [{"name": "r", "latent_dim": 2, "columns": [0]}]}', "--latent-dims", "7"],
     "--latent-dims (a JSON tree"),
    (["train", "--lengthscale-floor", "0.5", "--options", '{"lengthscale_floor": 0.1}'], "given twice"),
    (["train", "--model-error-folds", "0", "--model-error-iters", "5"], "--model-error-iters: not read"),
    (["demo", "--methods", "hgplvm,nonsense"], "--methods: unknown method(s) ['nonsense']"),
    (["demo", "--data", "clips", "--gaits", "4"], "--gaits / --gait-seconds"),
])
def test_options_this_way_of_training_does_not_read_are_errors_before_any_work(argv, message, tmp_path,
                                                                                monkeypatch, capsys):
    """They used to be ignored (or, for the demo's methods, refused after the training)."""
    _no_work(monkeypatch)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "clips").mkdir()
    out = ["--out", "m.safetensors"] if argv[0] == "train" else ["--out", "demo"]
    assert main([*argv, *out]) == 2
    assert message in capsys.readouterr().err


def test_output_paths_and_json_options_checked_before_any_work(tmp_path, monkeypatch, capsys):
    _no_work(monkeypatch)
    clip = tmp_path / "clip.bvh"
    clip.write_text("HIERARCHY\n")
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"x")
    joints = tmp_path / "j.npz"
    joints.write_bytes(b"x")
    a_file = tmp_path / "file.txt"
    a_file.write_text("")
    cases = [
        (["train", "--out", str(tmp_path)], "is a folder"),
        (["train", "--out", ""], "empty path"),
        (["train", str(clip), "--out", str(clip)], "is also an input"),
        (["train", str(tmp_path), "--out", str(tmp_path / "clip.bvh")], "is inside the input folder"),
        (["train", "--out", str(a_file / "sub" / "m.safetensors")], "is a file, not a folder"),
        (["train", "--out", str(model), "--tree", '{"nodes": 5}'], "--tree: "),
        (["train", "--out", str(model), "--options", '{"init": "random"}'], "--options: unknown model option"),
        (["fit", "--model", str(model), "--joints", str(joints), "--out", str(model)], "is also an input"),
        (["fit", "--model", str(model), "--joints", str(joints), "--out", str(tmp_path / "f.npz"),
          "--bvh", str(tmp_path)], "--bvh"),
        (["fit", "--model", str(model), "--joints", str(joints), "--out", str(tmp_path / "f.npz"),
          "--options", '{"starts": "a"}'], "'starts' must be an integer >= 1"),
        (["fit", "--model", str(model), "--joints", str(joints), "--out", str(tmp_path / "f.npz"),
          "--options", '{"history": 0}'], "'history' must be an integer >= 1"),
        (["fit", "--model", str(model), "--joints", str(joints), "--out", str(tmp_path / "f.npz"),
          "--options", '{"magic": 1}'], "unknown key"),
        (["evaluate", "--model", str(model), "--clips", str(tmp_path), "--json", str(tmp_path)], "is a folder"),
        (["evaluate", "--model", str(model), "--clips", str(tmp_path), "--noise", '{"sigma": 1}'], "unknown key"),
        (["evaluate", "--model", str(model), "--clips", str(tmp_path), "--noise", "loud"], "unknown setting"),
        (["evaluate", "--model", str(model), "--clips", str(tmp_path), "--methods", "raw,magic"], "unknown method"),
        (["demo", "--out", str(a_file)], "not a folder"),
        (["sample", str(model), str(joints), "--out", str(tmp_path)], "is a folder"),
        (["sample", str(model), str(joints), "--out", str(joints)], "is also an input"),
        (["train-encoder", str(model), "--out", str(tmp_path)], "is a folder"),  # not after the training
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err, (argv, err)
    assert clip.read_text() == "HIERARCHY\n" and model.read_bytes() == b"x"


def test_unexpected_errors_one_line_exit_1_and_debug_shows_the_traceback(monkeypatch, capsys, tmp_path):
    def bug(args):
        raise TypeError("something internal")

    monkeypatch.setattr(cli.demo, "run", bug)
    assert main(["demo", "--out", str(tmp_path / "d")]) == 1
    err = capsys.readouterr().err
    assert "unexpected TypeError: something internal" in err and err.count("\n") == 1
    with pytest.raises(TypeError):
        main(["--debug", "demo", "--out", str(tmp_path / "d")])

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli.demo, "run", interrupted)
    assert main(["demo", "--out", str(tmp_path / "d")]) == 130
    assert "interrupted" in capsys.readouterr().err


def test_help_does_not_import_torch():
    code = ("import sys\nfrom estimators.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "try:\n    main(['train', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('TORCH', 'torch' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    assert "TORCH False" in out.stdout


# ---------------------------------------------------------------------------------------------- joints files
def test_joints_csv_and_json_layouts(tmp_path):
    csv = tmp_path / "k.csv"
    csv.write_text("# from a keypoint tool\nframe,time,nose_x,nose_y,nose_z,nose_score,tail_x,tail_y,tail_z,tail_score,"
                   "tail_error\n0,0.0,1,2,3,0.9,4,5,6,1,0.1\n1,0.04,1.5,,3,0.5,4,5,6,,0\n")
    jf = read_joints(csv)
    assert jf.names == ("nose", "tail") and jf.joints.shape == (2, 2, 3)
    assert np.isnan(jf.joints[1, 0, 1]) and jf.joints[1, 0, 0] == 1.5 and jf.fps == pytest.approx(25.0)
    assert jf.confidence is not None and jf.confidence[1, 1] == 0.0 and jf.confidence[0, 0] == 0.9
    # reordered to the model's points; a point the file lacks is missing
    jf = read_joints(csv, [("root",), ("tail", "tail_end"), ("nose",)], num_joints=3)
    assert jf.joints.shape == (2, 3, 3) and np.isnan(jf.joints[:, 0]).all() and jf.joints[0, 2, 2] == 3.0
    js = tmp_path / "k.json"
    js.write_text(json.dumps({"joints": [[[0, 0, 1], None]], "names": ["a", "b"], "fps": 60}))
    jf = read_joints(js)
    assert jf.fps == 60 and np.isnan(jf.joints[0, 1]).all() and jf.joints[0, 0, 2] == 1.0
    bad = {
        "u.csv": ("a_x,a_y,a_z,speed\n1,2,3,4\n", "unknown column 'speed'"),
        "n.csv": ("a_x,a_y,a_z\n1,x,3\n", "line 2, column 'a_y': not a number"),
        "s.csv": ("a_x,a_y\n1,2\n", "lacks the column(s) a_z"),
        "i.csv": ("a_x,a_y,a_z\n1,inf,3\n", "infinite coordinate"),
        "c.json": ('{"joints": [[[1, 2, 3]]], "confidence": [[2]]}', "in [0, 1]"),
        "k.json": ('{"points": []}', 'an object with "joints"'),
        "r.json": ('{"joints": [[[1, 2]]]}', "shape (T, P, 3)"),
        "e.npz": ("", "not a readable .npz"),
        "x.txt": ("", "must be .npz, .npy, .csv or .json"),
    }
    for name, (text, message) in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(JointsFileError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
                           .replace("]", r"\]")):
            read_joints(tmp_path / name)
    with pytest.raises(JointsFileError, match="not the model's"):
        read_joints(csv, [("root",), ("nose",)])


@pytest.fixture(scope="module")
def small_model_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "m.safetensors"
    assert main(["train", "--gaits", "3", "--gait-seconds", "1", "--frames", "40", "--iters", "3", "--latent-dims",
                 "2", "--out", str(path), "--no-progress", "--threads", "1"]) == 0
    return path


def test_fit_csv_joints_carries_the_frame_rate_to_bvh(small_model_file, gait_clips, tmp_path, capsys):
    dm = DogModel.load(small_model_file)
    sk = dm.skeleton
    X = gait_clips[5].subsample(5).positions(include_end_sites=False)  # joints only, camera = world
    header = ["time"] + [f"{n}_{a}" for n in sk.names for a in "xyz"]
    rows = [",".join([f"{t / 12.5:.4f}"] + [f"{v:.6f}" for v in X[t].reshape(-1)]) for t in range(len(X))]
    (tmp_path / "j.csv").write_text(",".join(header) + "\n" + "\n".join(rows) + "\n")
    capsys.readouterr()
    assert main(["fit", "--model", str(small_model_file), "--joints", str(tmp_path / "j.csv"), "--out",
                 str(tmp_path / "f.npz"), "--bvh", str(tmp_path / "f.bvh"), "--no-progress",
                 "--options", '{"fine_iter": 3, "starts": 1, "hypotheses": 1}']) == 0
    assert "12.5 fps, the joints file" in capsys.readouterr().out
    motion = read_bvh(tmp_path / "f.bvh")
    assert motion.fps == pytest.approx(12.5, rel=1e-4) and motion.num_frames == len(X)
    # a truncated .npz: one line, exit 2, no output
    (tmp_path / "t.npz").write_bytes((tmp_path / "f.npz").read_bytes()[:100])
    assert main(["fit", "--model", str(small_model_file), "--joints", str(tmp_path / "t.npz"), "--out",
                 str(tmp_path / "g.npz"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "not a readable .npz" in err and err.count("\n") == 1 and not (tmp_path / "g.npz").exists()


def test_train_prints_an_estimate_and_ctrl_c_saves_the_best_state(gait_clips, tmp_path, monkeypatch, capsys):
    data = tmp_path / "clips"
    data.mkdir()
    for m in gait_clips[:3]:
        write_bvh(data / f"{m.name}.bvh", m)
    real_hook = cli.train._time_estimate

    def interrupting_hook(iters):
        estimate = real_hook(iters)

        def hook(model):
            estimate(model)
            fit = model.iter_fit

            def iter_fit(**kw):  # Ctrl-C inside the optimiser after two iterations
                states = fit(**kw)
                for i, s in enumerate(states):
                    yield s
                    if i == 1:
                        states.throw(KeyboardInterrupt)

            model.iter_fit = iter_fit

        return hook

    monkeypatch.setattr(cli.train, "_time_estimate", interrupting_hook)
    out = tmp_path / "m.safetensors"
    assert main(["train", str(data), "--out", str(out), "--frames", "40", "--iters", "50", "--latent-dims", "2",
                 "--no-progress", "--threads", "1"]) == 130
    captured = capsys.readouterr()
    assert "50 L-BFGS iterations take about" in captured.out
    assert f"saved the best state so far to {out}" in captured.err and "Traceback" not in captured.err
    dm = DogModel.load(out)
    assert dm.info["status"] == "interrupted" and dm.info["iterations"] == 2


def test_train_makes_the_encoder_by_default_for_the_dog_tree_on_clips(gait_clips, tmp_path, monkeypatch, capsys):
    """Issue #18: the dog (or flat) tree on motion capture trains the encoder too (the winning recipe); a
    JSON tree, the procedural gaits and --no-encoder do not."""
    from estimators.cli.train import default_encoder

    p = build_parser()
    assert default_encoder(p.parse_args(["train", "clips", "--out", "m.safetensors"]))
    assert not default_encoder(p.parse_args(["train", "clips", "--out", "m.safetensors", "--no-encoder"]))
    assert default_encoder(p.parse_args(["train", "clips", "--out", "m.safetensors", "--tree", "flat"]))
    assert not default_encoder(p.parse_args(["train", "clips", "--out", "m.safetensors", "--tree", '{"nodes": []}']))
    assert not default_encoder(p.parse_args(["train", "--out", "m.safetensors"]))  # the gaits
    assert default_encoder(p.parse_args(["train", "--out", "m.safetensors", "--encoder"]))
    data = tmp_path / "clips"
    data.mkdir()
    for m in gait_clips[:3]:
        write_bvh(data / f"{m.name}.bvh", m)
    calls = []

    def fake_train(dm, motions, **kw):  # the encoder's training itself: tests/estimators/test_dog_encoder.py
        calls.append(len(motions))
        dm.info["encoder"] = {"members": []}
        return {"seconds": 0.0}

    import estimators.dog_encoder

    monkeypatch.setattr(estimators.dog_encoder, "train_encoder_into", fake_train)
    out = tmp_path / "m.safetensors"
    for extra, trained in (([], True), (["--no-encoder"], False)):
        capsys.readouterr()
        assert main(["train", str(data), "--out", str(out), "--frames", "30", "--iters", "1", "--latent-dims", "2",
                     "--no-progress", "--threads", "1", "--model-error-folds", "0", *extra]) == 0
        printed = capsys.readouterr().out
        assert ("the dog encoder" in printed) is trained
        assert ("encoder" in DogModel.load(out).info) is trained
    assert calls == [3]

    def interrupted(dm, motions, **kw):  # Ctrl-C during the encoder: the trained tree is saved
        raise KeyboardInterrupt

    monkeypatch.setattr(estimators.dog_encoder, "train_encoder_into", interrupted)
    out.unlink()
    assert main(["train", str(data), "--out", str(out), "--frames", "30", "--iters", "1", "--latent-dims", "2",
                 "--no-progress", "--threads", "1", "--model-error-folds", "0"]) == 130
    assert "interrupted while training the dog encoder; saved the trained tree" in capsys.readouterr().err
    assert DogModel.load(out).prior.num_frames == 30


def test_demo_held_out_clips_are_new_combinations_not_copies():
    """The demo's held-out frames are farther from every training frame (heading-free features) than
    frames of the same gaits under other seeds: no training pose matches them as a whole."""
    from estimators.cli import demo_held_out_motions
    from estimators.dog import parts_for_skeleton, procedural_motions
    from skeleton.features import FeatureLayout

    train = procedural_motions(6, duration=1.0, seed=0)
    sk = train[0].skeleton
    layout = FeatureLayout.for_skeleton(sk, parts_for_skeleton(sk), ignore_joint_translations=True)

    def feats(motions):
        return np.concatenate([layout.to_features(m.subsample(3))[0] for m in motions])

    Y = feats(train)

    def nearest(motions):
        Z = feats(motions)
        return float(np.sqrt(((Z[:, None] - Y[None]) ** 2).sum(-1).min(1)).mean())

    copies = nearest(procedural_motions(3, duration=1.0, seed=1000))
    held_out = nearest(demo_held_out_motions(duration=1.0))
    assert held_out > 1.3 * copies, (held_out, copies)


def test_json_options_are_checked_against_the_dataclass_fields():
    from estimators.cli import CLIError, _dataclass_kwargs, _fit_options
    from estimators.simulate import NoiseModel

    d = _dataclass_kwargs(NoiseModel, {"occlusion_groups": [["tail", "head"]], "occluded_count": 1}, "--noise")
    assert NoiseModel(**d).occlusion_groups == (("tail", "head"),)
    assert _fit_options({"sigma": [0.02, 0.02, 0.04], "up": [0, -1, 0], "fine_iter": 5}, "--options")["sigma"] == (
        0.02, 0.02, 0.04)
    for bad in ({"sigma": -1}, {"sigma": [1, 2]}, {"hypotheses": 0}, {"scale_latents": 1}, {"loss": 3},
                {"tol": float("nan")}):
        with pytest.raises(CLIError):
            _fit_options(bad, "--options")


def test_an_interrupted_checkpoint_save_leaves_the_old_model_and_no_temporary(small_model_file, tmp_path,
                                                                              monkeypatch):
    import safetensors.torch

    path = tmp_path / "m.safetensors"
    path.write_bytes(small_model_file.read_bytes())
    dm = DogModel.load(path)
    real = safetensors.torch.save_file
    calls = []

    def interrupted(tensors, filename, metadata=None):
        calls.append(filename)
        real(tensors, filename, metadata=metadata)  # the temporary file written, then Ctrl-C as an exception
        raise KeyboardInterrupt

    monkeypatch.setattr(safetensors.torch, "save_file", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dm.save(path)
    assert path.read_bytes() == small_model_file.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.safetensors"]


def test_a_busy_machine_without_threads_gets_a_note_naming_the_fix(monkeypatch, capsys):
    from estimators.cli import _args

    cores = _args.max_threads()
    monkeypatch.setattr(os, "getloadavg", lambda: (cores + 0.2, 0.0, 0.0))
    note = _args.busy_machine_note(2)
    assert note is not None and "--threads 1" in note and f"{cores} cores" in note
    assert _args.busy_machine_note(1) is None           # one thread: nothing to say
    monkeypatch.setattr(os, "getloadavg", lambda: (max(0.0, cores - 1.0), 0.0, 0.0))
    assert _args.busy_machine_note(2) is None           # a core is free
    monkeypatch.setattr(os, "getloadavg", lambda: (cores + 0.2, 0.0, 0.0))
    import torch

    before = torch.get_num_threads()
    try:
        _args.set_threads(1)                           # an explicit count: set, no note
        assert torch.get_num_threads() == 1 and capsys.readouterr().err == ""
        torch.set_num_threads(2)
        _args.set_threads(None)                        # the default on a busy machine: the note
        assert "--threads 1" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)
