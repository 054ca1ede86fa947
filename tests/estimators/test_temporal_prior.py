"""Targets for a hidden leg over time in the whole-clip fit (estimators.temporal_prior and
SequenceOptions.hidden_prior), on procedural trots."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.dog import procedural_motions, train_dog_model
from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts
from estimators.temporal_prior import HiddenLeafPrior, clip_feature_sequences


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(1)
    clips = procedural_motions(12, duration=1.6, fps=20.0, seed=5)
    trots = [c for i, c in enumerate(clips) if i % 3 == 1]  # four trots
    model = train_dog_model(trots[:2], num_frames=None, max_iter=5, latent_dims=2, seed=0)
    return model, trots


def test_targets_come_from_the_clips_and_stay_inside_the_hidden_frames(setup):
    model, trots = setup
    seqs = clip_feature_sequences(model.layout, trots[:3], fps=20.0)
    assert [s.shape[0] for s in seqs] == [c.num_frames for c in trots[:3]]
    hp = HiddenLeafPrior.from_clips(model, trots[:3], fps=20.0, offsets=(-2, 0, 2), match="features")
    assert hp.conditional.num_particles == sum(s.shape[0] for s in seqs)
    assert hp.conditional.num_columns == 2 * seqs[0].shape[1]
    F = torch.as_tensor(clip_feature_sequences(model.layout, [trots[3]], fps=20.0)[0])
    leaves = list(model.prior.spec.leaves)
    hidden = torch.zeros(F.shape[0], len(leaves), dtype=torch.bool)
    k = leaves.index("front_left_leg")
    hidden[5:15, k] = True
    tg = hp.targets(model, F, hidden)
    assert list(tg) == ["front_left_leg"]
    rows, cols, mu = tg["front_left_leg"]
    assert rows.tolist() == list(range(5, 15)) and mu.shape == (10, cols.numel())
    pen = hp.penalty(tg, F.shape[0], torch.float64, F.shape[1])
    frames = torch.arange(F.shape[0])
    at_target = F.clone()
    at_target[rows[:, None], cols[None, :]] = mu
    assert torch.allclose(pen(at_target, frames), torch.zeros(F.shape[0], dtype=torch.float64))
    p = pen(F, frames)
    assert (p[:5] == 0).all() and (p[15:] == 0).all()
    with pytest.raises(ValueError, match="hidden must be"):
        hp.targets(model, F, hidden[:, :3])
    with pytest.raises(ValueError, match="weight"):
        HiddenLeafPrior(hp.conditional, weight=0.0)
    with pytest.raises(ValueError, match="mode"):
        HiddenLeafPrior(hp.conditional, mode="swap")
    with pytest.raises(ValueError, match="point_leaves"):
        HiddenLeafPrior(hp.conditional, match="points").targets(model, F, hidden)
    pts = HiddenLeafPrior.from_clips(model, trots[:3], fps=20.0, offsets=(-2, 0, 2))
    with pytest.raises(ValueError, match="columns"):  # a conditional of points, queried with features
        HiddenLeafPrior(pts.conditional, match="features").targets(model, F, hidden)


@pytest.mark.parametrize("mode", ["replace", "penalty"])
def test_the_whole_clip_fit_pulls_a_hidden_leg_to_its_targets(setup, mode):
    model, trots = setup
    truth = trots[3].positions(include_end_sites=True)
    sk = model.skeleton
    pp = np.asarray(point_parts(model.layout.parts, sk.names, sk.end_site_parents), dtype=object)
    X = truth + np.random.default_rng(0).normal(scale=0.01, size=truth.shape)
    leg = pp == "front_left_leg"
    X[8:20][:, leg] = np.nan  # the leg hidden for 0.6 s
    so = {"fps": 20.0, "iters": 20, "dynamics_weight": 0.0}
    hp = HiddenLeafPrior.from_clips(model, trots[:3], fps=20.0, offsets=(-2, 0, 2), weight=10.0, mode=mode)
    kw = dict(sequence=True, starts=2, hypotheses=2)
    plain = fit_to_joints(model, X, **kw, sequence_options=so)
    pulled = fit_to_joints(model, X, **kw, sequence_options={**so, "hidden_prior": hp})
    err = lambda r: np.linalg.norm(r.joints[8:20][:, leg] - truth[8:20][:, leg], axis=-1).mean()  # noqa: E731
    assert np.isfinite(pulled.joints).all()
    assert err(pulled) < err(plain)


def test_hgplvm_hidden_method_of_the_sequence_protocol(setup):
    from estimators.evaluate_sequence import sequence_methods

    model, trots = setup
    with pytest.raises(ValueError, match="hidden_prior"):
        sequence_methods(model, ["hgplvm_hidden"])
    hp = HiddenLeafPrior.from_clips(model, trots[:2], fps=20.0, offsets=(-1, 0, 1))
    (m,) = sequence_methods(model, ["hgplvm_hidden"], hidden_prior=hp)
    so = m.options["sequence_options"]
    assert so["hidden_prior"] is hp and so["dynamics_weight"] == 0.0 and m.options["sequence"]


def test_hgplvm_fit_hidden_prior_clips(setup, tmp_path, capsys):
    """``hgplvm fit --hidden-prior-clips DIR``: the whole-clip fit with the temporal targets of those clips;
    clear errors for a folder without clips and for the many-clips path."""
    from estimators.cli import main
    from skeleton import write_bvh

    model, trots = setup
    mf = tmp_path / "m.safetensors"
    model.save(mf)
    clips = tmp_path / "clips"
    clips.mkdir()
    for i, c in enumerate(trots[:2]):
        write_bvh(clips / f"t{i}.bvh", c)
    X = trots[3].positions(include_end_sites=True) + np.random.default_rng(1).normal(scale=0.01, size=(1, 1, 3))
    sk = model.skeleton
    pp = np.asarray(point_parts(model.layout.parts, sk.names, sk.end_site_parents), dtype=object)
    X[8:20][:, pp == "front_left_leg"] = np.nan
    jf = tmp_path / "j.npz"
    np.savez(jf, joints=X, fps=20.0)
    out = tmp_path / "fit.npz"
    args = ["fit", "--model", str(mf), "--joints", str(jf), "--out", str(out), "--threads", "1", "--no-progress",
            "--sequence-options", '{"iters": 5}', "--options", '{"starts": 2, "hypotheses": 2}']
    assert main(args + ["--hidden-prior-clips", str(clips)]) == 0
    assert out.exists() and np.isfinite(np.load(out)["joints"]).all()
    empty = tmp_path / "empty"
    empty.mkdir()
    out.unlink()
    assert main(args + ["--hidden-prior-clips", str(empty)]) == 2
    assert not out.exists()
    assert main(["fit", "--model", str(mf), str(jf), "--out-dir", str(tmp_path / "d"), "--hidden-prior-clips",
                 str(clips)]) == 2
    assert "one clip" in capsys.readouterr().err
    # the whole-clip fit from the command line with no frame rate anywhere (was a TypeError: fps None)
    np.savez(jf, joints=X)
    assert main(["fit", "--model", str(mf), "--joints", str(jf), "--out", str(out), "--threads", "1", "--no-progress",
                 "--sequence", "--sequence-options", '{"iters": 3, "dynamics_weight": 0}']) == 0


def test_replace_fraction_moves_the_hidden_columns_part_of_the_way(setup):
    """``replace_fraction`` after the penalty's windows: the hidden leg's fitted feature columns move that
    fraction of the way to the targets (the windows are the same fit), nothing else moves."""
    model, trots = setup
    truth = trots[3].positions(include_end_sites=True)
    sk = model.skeleton
    pp = np.asarray(point_parts(model.layout.parts, sk.names, sk.end_site_parents), dtype=object)
    X = truth + np.random.default_rng(2).normal(scale=0.01, size=truth.shape)
    X[8:20][:, pp == "front_left_leg"] = np.nan
    so = {"fps": 20.0, "iters": 10, "dynamics_weight": 0.0}
    conditional = HiddenLeafPrior.from_clips(model, trots[:3], fps=20.0, offsets=(-2, 0, 2)).conditional
    feats = {}
    for frac in (0.0, 0.5, 1.0):
        hp = HiddenLeafPrior(conditional, weight=10.0, replace_fraction=frac)
        r = fit_to_joints(model, X, sequence=True, starts=2, hypotheses=2,
                          sequence_options={**so, "hidden_prior": hp})
        feats[frac] = r.features
    cols = np.asarray(model.prior.leaf_columns("front_left_leg"))
    moved = feats[1.0] - feats[0.0]
    assert np.abs(moved[8:20][:, cols]).max() > 1e-4  # the targets differ from the penalty's fit
    np.testing.assert_allclose(feats[0.5], feats[0.0] + 0.5 * moved, atol=1e-8)
    others = np.setdiff1d(np.arange(feats[0.0].shape[1]), cols)
    np.testing.assert_allclose(feats[1.0][:, others], feats[0.0][:, others], atol=1e-10)
    assert HiddenLeafPrior(conditional, mode="replace").replace_fraction == 1.0
    assert HiddenLeafPrior(conditional).replace_fraction == 0.5
    for bad in (-0.1, 1.5, float("nan"), "half"):
        with pytest.raises(ValueError, match="replace_fraction"):
            HiddenLeafPrior(conditional, replace_fraction=bad)
