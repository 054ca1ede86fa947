"""Whole-clip fitting with learnt dynamics (estimators.sequence): a hidden segment filled by the dynamics
and not by per-frame fitting, overlapping windows, the fast dynamics mean, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.dog import procedural_motions, train_dog_model
from estimators.fit_options import FitOptions
from estimators.fitting import fit_to_joints
from estimators.sequence import _DynamicsMean, _windows, has_dynamics

LEGS = ["back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg"]


@pytest.fixture(scope="module")
def trots():
    clips = procedural_motions(8, duration=1.6, fps=20.0, seed=3)
    return [c for i, c in enumerate(clips) if i % 3 == 1]  # three trots


@pytest.fixture(scope="module")
def dyn_model(trots):
    torch.set_num_threads(1)
    return train_dog_model(trots[:2], num_frames=None, max_iter=20, latent_dims=2, seed=0,
                           model_options={"dynamics": ["root"] + LEGS})


def test_model_has_dynamics_with_clip_time_steps(dyn_model):
    assert has_dynamics(dyn_model)
    dyn = dyn_model.prior.dynamics["root"]
    assert torch.allclose(dyn.dt, torch.full_like(dyn.dt, 1 / 20.0))
    assert dyn.num_pairs == dyn_model.prior.num_frames - 2  # two clips, no pair across them


def test_dynamics_mean_matches_the_gp(dyn_model):
    prior = dyn_model.prior
    for n in ("root", "front_left_leg"):
        post = prior.dynamics_posterior(n)
        z = torch.randn(6, prior.nodes[n].latent_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        want, _ = prior.dynamics[n].predict(post, z)
        got = _DynamicsMean(prior.dynamics[n], post, torch.float64)(z)
        assert torch.allclose(got, want, atol=1e-8)


def test_hidden_segment_is_filled_by_the_dynamics(dyn_model, trots):
    truth = trots[2].positions(include_end_sites=True)
    X = truth + np.random.default_rng(0).normal(scale=0.01, size=truth.shape)
    hidden = slice(12, 22)  # half a second with nothing visible
    X[hidden] = np.nan
    per_frame = fit_to_joints(dyn_model, X, sequence=True, dynamics=False, starts=2, hypotheses=2)
    whole = fit_to_joints(dyn_model, X, sequence=True, starts=2, hypotheses=2,
                          sequence_options={"fps": 20.0, "window": 20, "overlap": 8, "iters": 25,
                                            "dynamics_weight": 1.0, "joint_accel": 30.0, "accel": 0.01,
                                            "rot_accel": 0.02, "smoothness": 0.0})
    assert per_frame.flagged[hidden].all() and not whole.flagged.any()
    err = lambda r: np.linalg.norm(r.joints - truth, axis=-1)  # noqa: E731
    e_pf, e_w = err(per_frame), err(whole)
    assert e_w[hidden].mean() < 0.5 * e_pf[hidden].mean()
    vis = np.ones(len(truth), bool)
    vis[hidden] = False
    assert e_w[vis].mean() < e_pf[vis].mean() + 0.005
    assert np.isfinite(whole.joints).all() and whole.joints.shape == truth.shape


def test_windows_cover_the_clip():
    for T, w, o in [(5, 10, 3), (100, 30, 10), (31, 30, 10)]:
        ws = _windows(T, w, o)
        cover = np.zeros(T, int)
        for a, b in ws:
            assert b - a <= w
            cover[a:b] += 1
        assert (cover >= 1).all() and ws[-1][1] == T


def test_bad_input(dyn_model, trots):
    truth = trots[2].positions(include_end_sites=True)
    with pytest.raises(ValueError, match="no joint is visible"):
        fit_to_joints(dyn_model, np.full_like(truth, np.nan), sequence=True)
    with pytest.raises(ValueError, match="unknown sequence options"):
        fit_to_joints(dyn_model, truth, sequence=True, sequence_options={"lag": 2})
    with pytest.raises(ValueError, match="window"):
        fit_to_joints(dyn_model, truth, sequence=True, sequence_options={"window": 10, "overlap": 10})


def test_command_line_options():
    from estimators.cli import build_parser
    from estimators.sequence_cli import dynamics_arg

    assert dynamics_arg("root") is True
    assert dynamics_arg("root, front_left_leg") == ["root", "front_left_leg"]
    assert dynamics_arg('{"nodes": ["root"], "order": 2}') == {"nodes": ["root"], "order": 2}
    with pytest.raises(ValueError, match="JSON"):
        dynamics_arg("{bad")
    p = build_parser()
    a = p.parse_args(["train", "--out", "m.safetensors", "--dynamics", "root", "--run", "5", "--every", "4"])
    assert a.dynamics == "root" and a.run == 5
    a = p.parse_args(["evaluate", "--model", "m", "--clips", "c", "--protocol", "sequence", "--window-seconds", "2"])
    assert a.protocol == "sequence" and a.window_seconds == 2.0
    a = p.parse_args(["fit", "--model", "m", "--joints", "j.npy", "--out", "o.npz", "--sequence",
                      "--sequence-options", '{"window": 60}'])
    assert a.sequence and a.sequence_options == '{"window": 60}'


@pytest.mark.parametrize("extra, named", [
    (["--protocol", "sequence", "--scheduler", "local"], "--scheduler"),
    (["--protocol", "sequence", "--every", "5", "--pca-dim", "4"], "--every, --pca-dim"),
    (["--protocol", "sequence", "--noise", '{"sigma_xy": 0}'], "--noise"),
    (["--protocol", "sequence", "--noise", "nonsense"], "--noise"),
    (["--window-seconds", "2"], "--window-seconds"),
    (["--workers", "2"], "--workers"),
])
def test_evaluate_rejects_options_the_protocol_does_not_read(extra, named, capsys):
    """An option of the other protocol is an error naming it, not silently ignored (before: --protocol sequence
    ran in-process whatever --scheduler said, and with the default noise whatever --noise said)."""
    from estimators.cli import main

    assert main(["evaluate", "--model", "missing.safetensors", "--clips", ".", *extra]) == 2
    err = capsys.readouterr().err
    assert named in err and any(m in err for m in ("not used by --protocol", "--noise: --protocol sequence takes",
                                                   "options of --scheduler"))


def test_fit_sequence_options_need_the_whole_clip_fit(capsys):
    from estimators.cli import main

    assert main(["fit", "--model", "missing.safetensors", "--joints", "j.npy", "--out", "o.npz",
                 "--sequence-options", '{"window": 60}']) == 2
    assert "--sequence-options are the whole-clip fit's" in capsys.readouterr().err
    assert main(["fit", "--model", "missing.safetensors", "--joints", "j.npy", "--out", "o.npz", "--workers", "2",
                 "--no-resume"]) == 2
    assert "--workers, --no-resume: options of many clips" in capsys.readouterr().err


def test_sequence_options_are_checked():
    from estimators.sequence import SequenceOptions, whole_clip_fit

    # NaN passed every `< 0` check (dynamics_weight=nan acted as 0); a float iters failed later with a TypeError
    for bad in ({"dynamics_weight": float("nan")}, {"smoothness": float("nan")}, {"joint_accel": float("inf")}):
        with pytest.raises(ValueError, match="must be a finite number"):
            SequenceOptions.from_mapping(bad)
    with pytest.raises(ValueError, match="iters must be an integer"):
        SequenceOptions.from_mapping({"iters": 2.5})
    with pytest.raises(ValueError, match="fps must be"):  # an instance is checked too (it passed unchecked)
        SequenceOptions.from_mapping(SequenceOptions(fps=-1.0))

    class Flat:
        kind = "flat"

    # an instance with dynamics_weight 0 asks for the whole-clip fit as the mapping does (it fell back per frame)
    assert whole_clip_fit(Flat(), SequenceOptions(dynamics_weight=0.0)) and whole_clip_fit(Flat(), {"dynamics_weight": 0})
    assert not whole_clip_fit(Flat(), SequenceOptions(dynamics_weight=1.0))

    assert SequenceOptions.from_mapping({"dynamics_variance": "reference"}).dynamics_variance == "reference"
    with pytest.raises(ValueError, match="dynamics_variance"):
        SequenceOptions.from_mapping({"dynamics_variance": "gp"})
    with pytest.raises(ValueError, match="window"):
        SequenceOptions.from_mapping({"window": 10, "overlap": 10})


def test_whole_clip_fit_of_a_model_without_dynamics(trots):
    torch.set_num_threads(1)
    plain = train_dog_model(trots[:2], num_frames=None, max_iter=5, latent_dims=2, seed=0)
    assert not has_dynamics(plain)
    truth = trots[2].positions(include_end_sites=True)[:12]
    X = truth + np.random.default_rng(1).normal(scale=0.01, size=truth.shape)
    X[4:8, 10:] = np.nan  # some points hidden for a while
    whole = fit_to_joints(plain, X, sequence=True, starts=2, hypotheses=2,
                          sequence_options={"fps": 20.0, "iters": 10, "dynamics_weight": 0.0})
    assert whole.timings.get("windows") is not None and not whole.flagged.any()
    assert np.isfinite(whole.joints).all() and whole.joints.shape == truth.shape
    for so in (None, {"fps": 20.0}):  # without dynamics_weight=0: today's smoothing
        smooth = fit_to_joints(plain, X, sequence=True, starts=2, hypotheses=2, smoothness=1.0, sequence_options=so)
        assert "windows" not in smooth.timings
    from estimators.sequence import fit_sequence

    with pytest.raises(ValueError, match="dynamics_weight"):
        fit_sequence(plain, X, options=FitOptions(sequence=True, sequence_options={"dynamics_weight": 1.0}))


def test_start_and_history_options_are_checked(trots):
    from estimators.sequence import SequenceOptions

    so = SequenceOptions.from_mapping({"start": "encoder", "start_refine": 0, "history": 5})
    assert so.start == "encoder" and so.start_refine == 0 and so.history == 5
    for bad, match in [({"start": "nearest"}, "start must be"), ({"start_refine": -1}, "start_refine"),
                       ({"start_refine": 2.5}, "start_refine"), ({"history": 0}, "history"),
                       ({"history": True}, "history")]:
        with pytest.raises(ValueError, match=match):
            SequenceOptions.from_mapping(bad)
    plain = train_dog_model(trots[:1], num_frames=None, max_iter=2, latent_dims=2, seed=0)
    X = trots[2].positions(include_end_sites=True)[:6]
    with pytest.raises(ValueError, match="encoder"):  # a model file without an encoder
        fit_to_joints(plain, X, sequence=True, sequence_options={"dynamics_weight": 0.0, "start": "encoder"})


def test_whole_clip_fit_from_the_encoder_start(tiny_model, gait_clips, tmp_path):
    """``start="encoder"``: the windows start from the dog encoder's latents (``start_refine`` per-frame
    iterations), and the whole-clip fit from there is smoother than its start."""
    from estimators.dog import DogModel
    from estimators.dog_encoder import train_dog_encoder
    from estimators.evaluate_sequence import acceleration_error
    from estimators.sequence import fit_sequence, sequence_start

    torch.set_num_threads(1)
    path = tmp_path / "enc.safetensors"
    tiny_model.save(path)
    dm = DogModel.load(path)
    train_dog_encoder(dm, hidden=(32, 32), draws=2, steps=60, batch=64, tune_steps=10, tune_batch=16, seed=0)
    truth = gait_clips[4].positions(include_end_sites=True)[:20]  # a held-out clip at 20 fps
    X = truth + np.random.default_rng(3).normal(scale=0.01, size=truth.shape)
    so = {"dynamics_weight": 0.0, "start": "encoder", "start_refine": 0, "iters": 30, "fps": 20.0,
          "joint_accel": 60.0, "smoothness": 0.3}  # a loose prior: the toy trot's paws accelerate fast
    opt = FitOptions(sequence=True, sequence_options=so)
    start = sequence_start(dm, X, options=opt)
    assert (start.start_index == -1).all()  # the encoder's start in every frame
    whole = fit_sequence(dm, X, options=opt, start=start)
    assert np.isfinite(whole.joints).all() and whole.joints.shape == truth.shape
    err = lambda r: float(np.linalg.norm(r.joints - truth, axis=-1).mean())  # noqa: E731
    assert acceleration_error(whole.joints, truth) < acceleration_error(start.joints, truth)
    assert err(whole) < err(start)
    again = fit_to_joints(dm, X, sequence=True, sequence_options={**so, "start_refine": 2})
    assert np.isfinite(again.joints).all() and "windows" in again.timings
