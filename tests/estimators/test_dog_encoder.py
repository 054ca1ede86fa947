"""The dog encoder (estimators.dog_encoder): training, saving in the model file, the fit's encoder path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from estimators.cli import main
from estimators.dog import DogModel
from estimators.dog_encoder import dog_encoder, train_dog_encoder
from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts, simulate_network


@pytest.fixture(scope="module")
def encoded(tiny_model, tmp_path_factory):
    """A copy of the tiny model with a small dog encoder, saved and loaded back."""
    path = tmp_path_factory.mktemp("enc") / "enc.safetensors"
    tiny_model.save(path)
    dm = DogModel.load(path)
    enc, rec = train_dog_encoder(dm, hidden=(64, 64), draws=4, steps=300, batch=128, tune_steps=30,
                                 tune_batch=32, seed=0)
    dm.save(path)
    return path, dm, enc, rec


@pytest.fixture(scope="module")
def sim(tiny_model, test_truth):
    sk = tiny_model.skeleton
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    return simulate_network(test_truth, pp, "default", seed=1)


def test_encoder_is_saved_in_the_model_file(encoded, sim):
    path, dm, enc, rec = encoded
    assert rec["samples"] == 4 * dm.prior.num_frames and rec["seconds"] > 0
    back = DogModel.load(path)
    enc2 = dog_encoder(back)
    assert enc2 is not None and enc2.net.config() == enc.net.config()
    a = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0)
    b = fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=0)
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-9)
    for k in dm.prior.nodes:
        assert a.latents[k].shape == (sim.joints.shape[0], dm.prior.nodes[k].latent_dim)


def test_encoder_fit_shapes_and_refinement_lowers_the_objective(encoded, sim, test_truth):
    _, dm, _, _ = encoded
    T = sim.joints.shape[0]
    r0 = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0)
    r5 = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=5, encoder_starts=0)
    for r in (r0, r5):
        assert r.joints.shape == (T, 27, 3) and np.isfinite(r.joints).all()
        assert (r.start_index == -1).all() and not r.flagged.any()
    assert (r5.objective <= r0.objective + 1e-9).all() and r5.objective.mean() < r0.objective.mean()
    # the encoder alone already lands near the pose: closer than the noisy input on visible joints
    vis = ~sim.occluded
    err0 = np.linalg.norm(r0.joints - sim.truth, axis=-1)[vis].mean()
    raw = np.linalg.norm(np.nan_to_num(sim.joints) - sim.truth, axis=-1)[vis].mean()
    assert err0 < raw
    # joints only (no end sites): the encoder reads the end sites as missing
    rj = fit_to_joints(dm, sim.joints[:, :21], sim.confidence[:, :21], init="encoder", refine=0)
    assert rj.joints.shape == (T, 21, 3) and np.isfinite(rj.joints).all()


def test_report_objective_false_skips_only_the_encoder_alones_objective(encoded, sim):
    _, dm, _, _ = encoded
    r0 = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0)
    fast = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0, report_objective=False)
    for k in ("joints", "map_joints", "features", "rotation", "translation", "local_rotations"):
        np.testing.assert_array_equal(getattr(fast, k), getattr(r0, k))  # the same answer
    assert np.isnan(fast.objective).all() and np.isfinite(r0.objective).all()
    # a refinement minimises the objective: reported regardless
    r2 = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=2, encoder_starts=0,
                       report_objective=False)
    assert np.isfinite(r2.objective).all()
    with pytest.raises(ValueError, match="report_objective"):
        fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0, report_objective="no")


def test_fast_setting_from_the_cli_and_the_harness(encoded, sim, tmp_path, capsys):
    from estimators.dog_encoder import FAST_OPTIONS
    from estimators.evaluate import default_methods

    path, dm, _, _ = encoded
    joints = tmp_path / "j.npz"
    np.savez(joints, joints=sim.joints, confidence=sim.confidence)
    out = tmp_path / "fast.npz"
    assert main(["fit", "--model", str(path), "--joints", str(joints), "--out", str(out), "--fast"]) == 0
    lib = fit_to_joints(dm, sim.joints, sim.confidence, **FAST_OPTIONS)
    with np.load(out) as f:
        np.testing.assert_allclose(f["joints"], lib.joints, atol=1e-12)
        assert np.isnan(f["objective"]).all()
    # many clips (estimators.batch): the same start as one clip (this used to be the multi-start)
    many = tmp_path / "many"
    assert main(["fit", "--model", str(path), str(joints), "--out-dir", str(many), "--scheduler", "serial", "--fast",
                 "--no-progress"]) == 0
    with np.load(many / "j.fit.npz") as f:
        np.testing.assert_allclose(f["joints"], lib.joints, atol=1e-12)
    assert main(["fit", "--model", str(path), str(joints), "--out-dir", str(many), "--scheduler", "serial",
                 "--no-resume", "--no-progress"]) == 0
    with np.load(many / "j.fit.npz") as f:
        assert (f["start_index"] == -1).all()  # --init auto: the encoder
    assert main(["fit", "--model", str(path), "--joints", str(joints), "--out", str(out), "--fast", "--refine", "3"]) == 2
    assert "--fast is the dog encoder's first network alone" in capsys.readouterr().err
    import argparse

    from estimators.cli.fit import _init

    # refine 0 whatever the encoder's default (a legacy encoder refines 10 by default)
    assert _init(argparse.Namespace(fast=True, init="auto", refine=None), dm, {}) == ("encoder", {"refine": 0})
    (m,) = default_methods(dm, ["encoder_fast"])
    assert m.options["encoder_members"] == 1 and m.options["report_objective"] is False


def test_encoder_beside_the_best_multistart_starts_combines_the_hypotheses(encoded, sim):
    _, dm, _, _ = encoded
    T = sim.joints.shape[0]
    alone = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=5, encoder_starts=0)
    both = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=5)  # encoder_starts=2: default
    assert both.joints.shape == (T, 27, 3) and np.isfinite(both.joints).all()
    # each frame's best of three hypotheses (the encoder's among them): a lower objective on average, a
    # training frame's start where one of the multi-start's won, and a combined pose beside the best one
    assert both.objective.mean() < alone.objective.mean()
    assert ((both.start_index == -1) | ((both.start_index >= 0) & (both.start_index < dm.prior.num_frames))).all()
    assert (both.start_index >= 0).any()
    assert not np.allclose(both.joints, both.map_joints)
    assert np.allclose(alone.joints, alone.map_joints)
    # at most `starts` of them
    one = fit_to_joints(dm, sim.joints[:3], sim.confidence[:3], init="encoder", refine=2, starts=1, encoder_starts=3)
    assert np.isfinite(one.joints).all()
    with pytest.raises(ValueError, match="encoder_starts"):
        fit_to_joints(dm, sim.joints[:2], init="encoder", encoder_starts=-1)


def test_model_without_encoder_still_fits_and_names_what_is_missing(tiny_model, sim):
    assert dog_encoder(tiny_model) is None
    res = fit_to_joints(tiny_model, sim.joints[:3], sim.confidence[:3], init="starts")
    assert np.isfinite(res.joints).all()
    with pytest.raises(ValueError, match="train-encoder"):
        fit_to_joints(tiny_model, sim.joints[:3], init="encoder")
    with pytest.raises(ValueError, match="refine"):
        fit_to_joints(tiny_model, sim.joints[:3], refine=3)
    with pytest.raises(ValueError, match="init must be"):
        fit_to_joints(tiny_model, sim.joints[:3], init="fast")


def test_bad_input_is_a_clear_error_on_the_encoder_path(encoded):
    _, dm, _, _ = encoded
    with pytest.raises(ValueError, match="no frame has at least"):
        fit_to_joints(dm, np.full((2, 27, 3), np.nan), init="encoder")
    with pytest.raises(ValueError, match="points per frame"):
        fit_to_joints(dm, np.zeros((2, 25, 3)), init="encoder")
    with pytest.raises(ValueError, match="free='all'"):
        fit_to_joints(dm, np.zeros((2, 27, 3)), init="encoder", free="root")


@pytest.mark.parametrize("options, message", [
    (["--window", "--hidden", "8", "--draws", "2", "--no-residual"],
     "--hidden, --draws, --no-residual: not read by --window"),
    (["--window", "--steps", "5", "--tune-lr", "1e-4", "--every", "3", "--mirror", "--clean-fraction", "0"],
     "--every, --steps, --tune-lr, --mirror, --clean-fraction: not read by --window"),
    (["--completion", "--residual-prior", "0.3", "--pose-metric", "distance", "--window-steps", "9"],
     "--residual-prior, --pose-metric, --window-steps: not read by --completion"),
    (["--points", "--hidden", "8", "--no-online"], "--hidden, --no-online: not read by --points"),
    (["--window-draws", "2", "--completion-steps", "5"],
     "--window-draws, --completion-steps: not read by the per-frame dog encoder"),
    (["--no-online", "--tune-every", "2", "--clean-fraction", "0.2"],
     "--tune-every, --clean-fraction: not read with --no-online"),
    (["--no-residual", "--residual-prior", "0.3"], "--residual-prior: not read with --no-residual"),
])
def test_cli_option_the_mode_does_not_read_is_an_error(tmp_path, capsys, options, message):
    # they used to be ignored silently; the check runs before the model file is read
    assert main(["train-encoder", str(tmp_path / "none.safetensors"), *options]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("options", [
    ["--window", "--residual-prior", "0", "--pose-metric", "distance", "--window-steps", "9", "--window-draws", "2"],
    ["--completion", "--weight-decay", "1.0", "--completion-steps", "5", "--completion-draws", "1"],
    ["--points", "--weight-decay", "0.5", "--seed", "2", "--threads", "1"],
    ["--no-online", "--every", "3", "--draws", "2", "--no-residual", "--pose-metric", "distance", "--members", "1"],
    ["--mirror", "--tune-every", "2", "--clean-fraction", "0", "--residual-prior", "0.3", "--weight-decay", "1e-4"],
])
def test_cli_options_the_mode_reads_pass_the_check(tmp_path, capsys, options):
    assert main(["train-encoder", str(tmp_path / "none.safetensors"), *options]) == 2
    assert "no model file" in capsys.readouterr().err  # past the check, at loading


def test_cli_adds_an_encoder_and_fit_uses_it(tiny_model, sim, tmp_path, capsys):
    path = tmp_path / "m.safetensors"
    tiny_model.save(path)
    joints = tmp_path / "j.npz"
    np.savez(joints, joints=sim.joints[:4], confidence=sim.confidence[:4])
    assert main(["train-encoder", str(path), "--hidden", "16", "--steps", "20", "--tune-steps", "2", "--draws", "1",
                 "--heads", "2", "--online", "--mirror", "--tune-every", "3", "--weight-decay", "1e-4",
                 "--no-progress"]) == 0
    back = DogModel.load(path)
    assert dog_encoder(back).heads == 2
    assert back.info["encoder"]["online"] and back.info["encoder"]["mirror"]
    assert main(["fit", "--model", str(path), "--joints", str(joints), "--out", str(tmp_path / "f.npz"),
                 "--refine", "0"]) == 0
    with np.load(tmp_path / "f.npz") as f:
        assert (f["start_index"] == -1).all()  # the encoder's start, not a training frame's
    # a clip (--sequence) on a model with an encoder: the multi-start by default (this was an error), the
    # encoder's start of the whole-clip fit with --init encoder, which needs the whole-clip path
    fit = ["fit", "--model", str(path), "--joints", str(joints), "--out", str(tmp_path / "s.npz"), "--sequence",
           "--no-progress"]
    whole = ["--sequence-options", '{"dynamics_weight": 0, "iters": 2}']
    assert main(fit + whole) == 0
    with np.load(tmp_path / "s.npz") as f:
        assert (f["start_index"] >= 0).all() and np.isfinite(f["joints"]).all()
    assert main(fit + whole + ["--init", "encoder", "--refine", "0"]) == 0  # the encoder alone as the start
    with np.load(tmp_path / "s.npz") as f:
        assert (f["start_index"] == -1).all() and np.isfinite(f["joints"]).all()
    capsys.readouterr()
    assert main(fit + ["--init", "encoder"]) == 2
    assert "needs the whole-clip fit" in capsys.readouterr().err
    assert main(["train-encoder", str(tmp_path / "none.safetensors")]) == 2
    assert "no model file" in capsys.readouterr().err
    # --refine without the encoder's start was silently ignored; now a clear error
    assert main(fit + whole + ["--refine", "3"]) == 2
    assert "--refine counts iterations after the dog encoder's start" in capsys.readouterr().err
    assert main(["fit", "--model", str(path), "--joints", str(joints), "--out", str(tmp_path / "g.npz"),
                 "--init", "starts", "--refine", "3"]) == 2
    assert "needs --init encoder" in capsys.readouterr().err


def test_multi_head_encoder_keeps_the_head_the_data_term_prefers(tiny_model, sim, tmp_path):
    from estimators.encoder_fit import _best_head
    from estimators.fit_options import FitOptions
    from estimators.fit_problem import Fitter
    from estimators.fitting import _stages
    from estimators.weights import fitting_weights

    path = tmp_path / "h.safetensors"
    tiny_model.save(path)
    dm = DogModel.load(path)
    enc, rec = train_dog_encoder(dm, hidden=(32,), draws=2, steps=100, batch=64, tune_steps=10, tune_batch=16,
                                 heads=3, seed=0)
    assert enc.heads == 3 and rec["heads"] == 3
    dm.save(path)
    back = dog_encoder(DogModel.load(path))
    assert back is not None and back.heads == 3
    res = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0)
    assert np.isfinite(res.joints).all() and res.joints.shape == sim.joints.shape
    # the head kept is the one of lowest robust data term among the three
    X = sim.joints
    W = fitting_weights(X, dm.skeleton, sim.confidence)
    fitter = Fitter(dm, X, W, dm.skeleton, FitOptions())
    dec = _stages(dm, FitOptions())[-1].decoder
    a, w = fitter.y, fitter.w
    canon, _, _ = enc.canonicalise(a.double(), w.double(), fitter.u.double(), fitter.U.double(), fitter.sigma.double())
    heads = enc.latent_heads(canon, w > 0)
    best = _best_head(fitter, dec, heads, a, w)
    T = X.shape[0]
    data = []
    for k in range(3):
        zk = {n: v[:, k].to(fitter.dtype) for n, v in heads.items()}
        if "residual" in dec.dims and "residual" not in zk:  # an encoder without the residual head
            zk["residual"] = torch.zeros(T, dec.num_columns, dtype=fitter.dtype)
        q = fitter.body.points(dec.features(zk)) @ fitter.U.T
        data.append(fitter._realign(a, w, q, torch.arange(T)[:, None])[2][:, 0])
    pick = torch.stack(data, 1).argmin(1)
    for n, v in best.items():
        assert torch.equal(v, heads[n][torch.arange(T), pick].to(v.dtype))


def test_fit_targets_give_stage_one_the_extra_poses(tiny_model, gait_clips, tmp_path):
    from estimators.dog_encoder import _fitted_latents

    kw = dict(hidden=(16,), draws=1, steps=5, batch=16, tune_steps=0, seed=0, attach=False, every=8)
    extra = gait_clips[4:5]
    n_extra = extra[0].subsample(8).num_frames
    _, plain = train_dog_encoder(tiny_model, motions=extra, fit_targets=False, **kw)
    _, fitted = train_dog_encoder(tiny_model, motions=extra, **kw)  # fit_targets: on by default
    N = tiny_model.prior.num_frames
    assert plain["stage1_samples"] == N and plain["samples"] == N + n_extra
    assert fitted["stage1_samples"] == N + n_extra and fitted["fit_seconds"] > 0
    # the targets are the multi-start fit's latents of the clean poses
    poses = extra[0].subsample(8).positions(include_end_sites=True)[:3]
    names = list(tiny_model.prior.nodes)
    Z = _fitted_latents(tiny_model, poses, names)
    res = fit_to_joints(tiny_model, poses)
    assert Z.shape == (3, sum(tiny_model.prior.nodes[n].latent_dim for n in names))
    np.testing.assert_allclose(Z.numpy(), np.concatenate([res.latents[n] for n in names], 1), rtol=1e-5, atol=1e-6)


def test_online_samples_are_fresh_draws_with_the_protocols_masks(encoded, test_truth):
    from estimators.dog_encoder import online_samples

    _, dm, enc, _ = encoded
    poses = np.concatenate([test_truth, test_truth])
    B = poses.shape[0]
    g = np.random.default_rng(0)
    x1, m1, t1 = online_samples(dm, enc, poses, "default", g)
    x2, m2, t2 = online_samples(dm, enc, poses, "default", g)
    assert x1.shape == m1.shape == (B, 81) and t1.shape == (B, 27, 3)
    assert x1.dtype == torch.float32 and m1.dtype == torch.bool
    # the mask is per point (its three coordinates together); some legs are hidden, most points seen
    pts = m1.reshape(B, 27, 3)
    assert (pts == pts[..., :1]).all() and 0.7 < float(m1.float().mean()) < 1.0 and not m1.all()
    assert not torch.equal(x1, x2)  # a new draw per call
    # the canonical truth is the clean pose rigidly moved: its bone lengths are the pose's
    d = lambda p: np.linalg.norm(p[:, 1:21] - p[:, dm.skeleton.parents[1:21]], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(t1.double().numpy()), d(poses), atol=1e-4)
    # visible canonical values are near the truth (noise ~20-40 mm; outliers rare); hidden ones finite
    err = (x1.reshape(B, 27, 3) - t1).norm(dim=-1)[pts[..., 0]]
    assert float(err.median()) < 0.08
    assert torch.isfinite(x1).all()
    with pytest.raises(ValueError, match="poses must be"):
        online_samples(dm, enc, poses[:, :21], "default", g)


def test_clean_fraction_gives_exact_points_where_seen(encoded, test_truth):
    from estimators.dog_encoder import EncoderTrainOptions, online_samples

    _, dm, enc, _ = encoded
    poses = np.concatenate([test_truth, test_truth])
    B = poses.shape[0]
    g = np.random.default_rng(1)

    def errors(frac):
        x, m, t = online_samples(dm, enc, poses, "default", g, clean_fraction=frac)
        pts = m.reshape(B, 27, 3)[..., 0]
        return (x.reshape(B, 27, 3) - t).norm(dim=-1), pts

    err, seen = errors(1.0)  # exact where seen (float32), the protocol's legs still hidden
    assert float(err[seen].max()) < 1e-4 and not seen.all()
    err, seen = errors(0.5)  # about half the frames exact, the others noisy
    exact = ((err < 1e-4) | ~seen).all(1).float().mean()
    assert 0.3 < float(exact) < 0.7
    with pytest.raises(ValueError, match="clean_fraction"):
        online_samples(dm, enc, poses, "default", g, clean_fraction=1.5)
    for bad in (dict(clean_fraction=-0.1), dict(clean_fraction=float("nan")), dict(clean_fraction=1.5)):
        with pytest.raises(ValueError, match="clean_fraction"):
            EncoderTrainOptions(**bad)


def test_mirror_swaps_left_and_right_and_keeps_the_bones(encoded, test_truth):
    from estimators.dog_encoder import mirror_pairs, mirror_points

    _, dm, _, _ = encoded
    sk = dm.skeleton
    perm = mirror_pairs(sk.names, sk.end_site_parents)
    names = list(sk.names)
    assert sorted(perm.tolist()) == list(range(27)) and (perm[perm] == np.arange(27)).all()
    assert names[perm[names.index("LeftArm")]] == "RightArm" and perm[names.index("Head")] == names.index("Head")
    esp = list(sk.end_site_parents)  # the left hand's end site goes to the right hand's
    assert perm[21 + esp.index(names.index("LeftHand"))] == 21 + esp.index(names.index("RightHand"))
    P = test_truth[:10]
    Q = mirror_points(P, perm)
    parents = np.concatenate([[-1], sk.parents[1:], sk.end_site_parents])
    bl = lambda p: np.linalg.norm(p[:, 1:] - p[:, parents[1:]], axis=-1)  # noqa: E731
    np.testing.assert_allclose(bl(Q), bl(P)[:, perm[1:] - 1], atol=1e-12)  # each bone is its mirror's
    np.testing.assert_allclose(bl(Q), bl(P), atol=2e-5)  # and the MANN dog is symmetric to 0.02 mm
    np.testing.assert_allclose(mirror_points(Q, perm), P, atol=1e-12)
    # the mirrored right arm is the left arm's reflection
    la, ra = names.index("LeftArm"), names.index("RightArm")
    np.testing.assert_allclose(Q[:, ra], P[:, la] * np.array([-1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="no mirror joint"):
        mirror_pairs(["Hips", "LeftArm"], [])


def test_online_stage_two_from_a_trained_start_and_the_options_errors(encoded, gait_clips):
    from estimators.dog_encoder import EncoderTrainOptions

    _, dm, enc, _ = encoded
    kw = dict(draws=1, tune_steps=3, tune_batch=8, seed=0, attach=False)
    enc2, rec = train_dog_encoder(dm, motions=gait_clips[4:5], start=enc, online=True, tune_every=3, mirror=True,
                                  weight_decay=1e-4, **kw)
    assert rec["online"] and rec["mirror"] and rec["steps"] == 0 and rec["loss"] is None
    assert rec["tune_poses"] == dm.prior.num_frames + gait_clips[4].subsample(3).num_frames
    assert enc2.net is not enc.net and enc2.net.config()["hidden"] == enc.net.config()["hidden"]
    moved = any(not torch.equal(a, b) for a, b in zip(enc2.net.parameters(), enc.net.parameters(), strict=True))
    assert moved
    for bad, match in [(dict(online=False, mirror=True), "online"), (dict(tune_every=0), "tune_every"),
                       (dict(weight_decay=-1.0), "weight_decay"), (dict(draws=0), "draws")]:
        with pytest.raises(ValueError, match=match):
            EncoderTrainOptions(**bad)


@pytest.mark.parametrize(("bad", "match"), [
    (dict(lr=-1e-3), "lr must be a finite number > 0, got -0.001"), (dict(lr=0.0), r"\.lr must be"),
    (dict(lr=float("nan")), r"\.lr must be .* got nan"), (dict(tune_lr=0.0), "tune_lr must be"),
    (dict(tune_lr=-1.0), "tune_lr must be"), (dict(tune_lr=float("inf")), "tune_lr must be .* got inf"),
    (dict(tune_steps=float("nan")), "tune_steps must be an integer >= 0, got nan"),
    (dict(heads=2.5), "heads must be an integer >= 1, got 2.5"), (dict(heads=True), "heads must be an integer"),
    (dict(steps=100.0), "steps must be an integer"), (dict(noise="bogus"), "noise must be .* got 'bogus'"),
    (dict(noise=3), "noise must be"), (dict(hidden=(-5,)), r"hidden must be .* got \(-5,\)"),
    (dict(hidden=()), "hidden must be"), (dict(hidden="512"), "hidden must be"), (dict(hidden=(8, 2.5)), "hidden"),
    (dict(online=1), "online must be True or False, got 1"), (dict(residual="no"), "residual must be True or False"),
    (dict(residual=False, residual_prior=0.3), "residual_prior needs residual=True, got 0.3"),
    (dict(online=False, clean_fraction=0.2), "clean_fraction needs online=True, got 0.2"),
    (dict(online=False, tune_every=3), "tune_every needs online=True, got 3"),
    (dict(clean_fraction=True), "clean_fraction must be in"),
])
def test_encoder_train_options_refuse_bad_values(bad, match):
    """Each bad field is a ValueError naming it and its value, before any training (they passed, or were
    truncated, or were ignored and recorded: a residual prior without the head read as a legacy encoder); the
    defaults and the combinations the callers pass stay valid."""
    from estimators.dog_encoder import EncoderTrainOptions
    from estimators.simulate import NOISE_PRESETS

    with pytest.raises(ValueError, match=match):
        EncoderTrainOptions(**bad)
    EncoderTrainOptions()
    EncoderTrainOptions(online=False, residual=False)  # the CLI's --no-online --no-residual: the defaults passed
    EncoderTrainOptions(online=False, residual=False, residual_prior=0.0, tune_every=1, clean_fraction=0.5)
    EncoderTrainOptions(hidden=[np.int64(8)], steps=np.int64(3), tune_steps=0, noise=NOISE_PRESETS["clean"])
    EncoderTrainOptions(residual=True, residual_prior=0.3, online=True, tune_every=3, mirror=True, clean_fraction=0.0)


def test_residual_head_predicts_the_pose_off_the_mean_manifold(tiny_model, sim, tmp_path):
    """``residual=True``: the network also predicts the decoder's feature residual, trained in stage 2 from a
    zero start; the fit decodes GP means + residual (dropped where the decoder has none); saved and loaded."""
    path = tmp_path / "r.safetensors"
    tiny_model.save(path)
    dm = DogModel.load(path)
    kw = dict(hidden=(32,), draws=2, steps=100, batch=64, tune_steps=40, tune_batch=16, seed=0)
    enc, rec = train_dog_encoder(dm, residual=True, **kw)
    D = dm.prior.num_columns
    assert enc.net.outputs[-1] == ("residual", D) and rec["residual"] is True
    canon = torch.zeros(3, enc.num_points, 3, dtype=torch.float64)
    heads = enc.latent_heads(canon + torch.as_tensor(enc.template), torch.ones(3, enc.num_points, dtype=torch.bool))
    assert heads["residual"].shape == (3, 1, D) and heads["residual"].abs().max() > 0  # stage 2 moved it
    dm.save(path)
    back = DogModel.load(path)
    with_res = fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=0)
    from estimators.decoding import TreeDecoder

    dec = TreeDecoder(back.prior, "all")  # the GP means alone, at the encoder's latents
    with torch.no_grad():
        means = dec.features({n: torch.as_tensor(with_res.latents[n], dtype=torch.float64) for n in dec.dims})
    assert np.abs(with_res.features - means.numpy()).max() > 1e-6  # the residual moved the decoded features
    assert np.isfinite(with_res.joints).all()
    refined = {m: fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=3, encoder_residual=m,
                              encoder_starts=0)
               for m in ("all", "unseen", "none")}
    assert all(np.isfinite(r.joints).all() for r in refined.values())
    assert np.abs(refined["all"].features - refined["none"].features).max() > 1e-6  # the start matters
    alone = fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=0, encoder_residual="none")
    np.testing.assert_allclose(alone.features, with_res.features, atol=1e-12)  # refine=0: always all of it
    with pytest.raises(ValueError, match="encoder_residual"):
        fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=3, encoder_residual="some")
    _, rec_p = train_dog_encoder(dm, residual=True, residual_prior=0.3, attach=False, **kw)
    assert rec_p["residual_prior"] == 0.3 and rec["residual_prior"] == 0.0 and math.isfinite(rec_p["tune_loss"])
    with pytest.raises(ValueError, match="residual_prior"):
        train_dog_encoder(dm, residual=True, residual_prior=-1.0, attach=False, **kw)
    with pytest.raises(ValueError, match="residual"):  # a start without the head does not fit a run with it
        plain, _ = train_dog_encoder(dm, residual=False, attach=False, **kw)
        train_dog_encoder(dm, start=plain, residual=True, attach=False, **kw)


def test_harness_methods_of_the_encoder(encoded, tiny_model, gait_clips):
    """``hgplvm evaluate --methods encoder,encoder_refine``: the encoder alone and refined, per frame; a model
    without an encoder is a clear error."""
    from estimators.evaluate import METHODS, default_methods, evaluate

    assert {"encoder", "encoder_refine"} <= set(METHODS)
    with pytest.raises(ValueError, match="needs a model file with a dog encoder"):
        default_methods(tiny_model, ["encoder"])
    _, dm, _, _ = encoded
    meths = default_methods(dm, ["encoder", "encoder_refine"])
    assert [m.options["refine"] for m in meths] == [0, 10] and all(m.options["init"] == "encoder" for m in meths)
    res = evaluate(meths[:1], gait_clips[:1], every=10, seeds=(0,))
    assert np.isfinite(res["methods"]["encoder"]["mpjpe"])
    # the batch harness ships the methods pickled (`hgplvm evaluate --scheduler serial|local|ADDRESS`): the
    # encoder travels with the model (it was lost there before session 15: "needs a model file with ...")
    from estimators.batch import evaluate_many

    many = evaluate_many(meths[:1], gait_clips[:1], scheduler="serial", every=10, seeds=(0,))
    assert many["methods"]["encoder"]["mpjpe"] == pytest.approx(res["methods"]["encoder"]["mpjpe"], rel=1e-9)


def test_ensemble_members_average_their_decoded_features(tiny_model, sim, tmp_path, capsys):
    """``add_member``: more networks of the dog encoder (other seeds), saved in the file; the fit decodes the
    members' mean features (the first member's latents, the residual that makes up the difference)."""
    from estimators.decoding import TreeDecoder
    from estimators.dog_encoder import member_name
    from hgplvm.encoder import get_encoder

    path = tmp_path / "e.safetensors"
    tiny_model.save(path)
    kw = dict(hidden=(32,), draws=2, steps=60, batch=64, tune_steps=10, tune_batch=16)
    dm = DogModel.load(path)
    with pytest.raises(ValueError, match="no dog encoder to add a member to"):
        train_dog_encoder(dm, add_member=True, seed=1, **kw)
    train_dog_encoder(dm, seed=0, **kw)
    one = fit_to_joints(dm, sim.joints, sim.confidence, init="encoder", refine=0)
    dm2 = DogModel.load(path)
    train_dog_encoder(dm2, seed=1, **kw)
    two_alone = fit_to_joints(dm2, sim.joints, sim.confidence, init="encoder", refine=0)
    _, rec = train_dog_encoder(dm, add_member=True, seed=1, **kw)
    assert rec["member"] == 1 and get_encoder(dm.prior, member_name(1)) is not None
    dm.save(path)
    back = DogModel.load(path)
    enc = dog_encoder(back)
    assert enc is not None and len(enc.members) == 1
    both = fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=0)
    # the seed-1 member trained alone and as a member from the same seed are the same network
    np.testing.assert_allclose(both.features, 0.5 * (one.features + two_alone.features), atol=1e-6)
    dec = TreeDecoder(back.prior, "all")  # the first member's latents are kept
    assert all(np.allclose(both.latents[n], one.latents[n]) for n in dec.dims)
    refined = fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=2)
    assert np.isfinite(refined.joints).all()
    first = fit_to_joints(back, sim.joints, sim.confidence, init="encoder", refine=0, encoder_members=1)
    np.testing.assert_allclose(first.features, one.features, atol=1e-9)  # the first member alone
    with pytest.raises(ValueError, match="encoder_members"):
        fit_to_joints(back, sim.joints, sim.confidence, init="encoder", encoder_members=-1)
    train_dog_encoder(back, seed=2, **kw)  # a new first member drops the old ensemble
    assert dog_encoder(back).members == []
    back.save(path)
    # the command line adds a member and says so
    assert main(["train-encoder", str(path), "--hidden", "32", "--steps", "30", "--tune-steps", "0",
                 "--add-member", "--seed", "3", "--no-progress"]) == 0
    assert "ensemble has 2 networks" in capsys.readouterr().out
    assert len(dog_encoder(DogModel.load(path)).members) == 1
    assert DogModel.load(path).info["encoder"]["members"][0]["seed"] == 3
    assert main(["train-encoder", str(path), "--hidden", "32", "--steps", "30", "--tune-steps", "0",
                 "--members", "3", "--no-progress"]) == 0  # a new ensemble of three, seeds 0, 1, 2
    assert "ensemble has 3 networks" in capsys.readouterr().out
    back = DogModel.load(path)
    assert len(dog_encoder(back).members) == 2 and [m["seed"] for m in back.info["encoder"]["members"]] == [1, 2]
    # the members alternate the decoded-pose metric: squared, distance, squared
    assert back.info["encoder"]["pose_metric"] == "squared"
    assert [m["pose_metric"] for m in back.info["encoder"]["members"]] == ["distance", "squared"]


def test_default_refinement_follows_how_the_encoder_was_trained(tiny_model, sim, tmp_path):
    """The encoder alone by default (trained at residual prior 0, the default); 10 iterations beside the best
    starts for one trained with the fit's residual prior (files of sessions 8-9), ``"all"`` of its residual."""
    from estimators.dog_encoder import REFINE_ITERATIONS

    kw = dict(hidden=(32,), draws=2, steps=60, batch=64, tune_steps=10, tune_batch=16, seed=0)
    path = tmp_path / "d.safetensors"
    tiny_model.save(path)
    new = DogModel.load(path)
    train_dog_encoder(new, **kw)
    assert dog_encoder(new).legacy is False
    np.testing.assert_allclose(fit_to_joints(new, sim.joints, sim.confidence, init="encoder").features,
                               fit_to_joints(new, sim.joints, sim.confidence, init="encoder", refine=0).features)
    old = DogModel.load(path)
    train_dog_encoder(old, residual_prior=0.3, **kw)
    assert dog_encoder(old).legacy is True
    np.testing.assert_allclose(
        fit_to_joints(old, sim.joints, sim.confidence, init="encoder").features,
        fit_to_joints(old, sim.joints, sim.confidence, init="encoder", refine=REFINE_ITERATIONS,
                      encoder_residual="all").features)


def test_a_flat_gplvm_takes_an_encoder_too(tiny_model, sim):
    """The flat baselines can be given the same encoder (#18's comparison): its one node in the all-latent
    stage, so that the encoder's feature residual is decoded."""
    from estimators.baselines import flat_model

    flat = flat_model(tiny_model, 2, max_iter=5)
    train_dog_encoder(flat, hidden=(32,), draws=2, steps=60, batch=64, tune_steps=10, tune_batch=16, seed=0)
    res = fit_to_joints(flat, sim.joints, sim.confidence, init="encoder")
    assert np.isfinite(res.joints).all() and res.joints.shape == sim.joints.shape
    from estimators.decoding import TreeDecoder

    dec = TreeDecoder(flat.prior, "all")  # the GP mean alone at the encoder's latent
    with torch.no_grad():
        means = dec.features({n: torch.as_tensor(res.latents[n], dtype=torch.float64) for n in dec.dims})
    assert np.abs(res.features - means.numpy()).max() > 1e-6  # the residual is decoded
    refined = fit_to_joints(flat, sim.joints, sim.confidence, init="encoder", refine=2)
    assert np.isfinite(refined.joints).all()
    plain = fit_to_joints(flat, sim.joints[:3], sim.confidence[:3])  # the multi-start of a flat model still fits
    assert np.isfinite(plain.joints).all()
