"""The window encoder (estimators.window_encoder): the frames around each one -> its latents; its start and
targets in the whole-clip fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.alignment import up_rotation
from estimators.dog import DogModel
from estimators.dog_encoder import dog_encoder
from estimators.fitting import fit_to_joints
from estimators.window_encoder import (
    WindowEncoder,
    WindowEncoderTargets,
    WindowTrainOptions,
    _widened,
    train_window_encoder,
    window_encoder,
)

FPS = 20.0  # the procedural gait clips' frame rate
U_AXIS = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)


@pytest.fixture(scope="module")
def windowed(tiny_encoded, gait_clips, tmp_path_factory):
    """A copy of the tiny model with a small per-frame encoder and a window encoder, saved and loaded back."""
    path, dm = tiny_encoded(tmp_path_factory.mktemp("win"))
    enc, rec = train_window_encoder(dm, gait_clips[:4], fps=FPS, offsets=(-4, -2, 0, 2, 4), draws=2, steps=40,
                                    batch=32)
    dm.save(path)
    return path, DogModel.load(path), enc, rec


def _frame_inputs(T: int, P: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(T, P, 3, generator=g, dtype=torch.float64) * 0.2
    a[..., 1] += 0.5
    w = (torch.rand(T, P, generator=g) > 0.2).double()
    return a * w[..., None], w


def test_widened_network_is_the_per_frame_encoder(windowed):
    """Before training, the window network reads the centre frame with the per-frame encoder's weights and
    ignores the others: its outputs are the per-frame encoder's."""
    _, dm, _, _ = windowed
    frame = dog_encoder(dm)
    we = WindowEncoder(_widened(frame, (-3, 0, 1, 5), FPS))
    a, w = _frame_inputs(12, frame.num_points)
    U, sigma = up_rotation(U_AXIS), torch.full((3,), 0.015, dtype=torch.float64)
    frames = torch.arange(12)
    hw = we.clip_heads(a, w, frames, U_AXIS, U, sigma)
    hf = frame.clip_heads(a, w, frames, U_AXIS, U, sigma)
    assert set(hw) == set(hf)
    for k in hf:
        np.testing.assert_allclose(hw[k].numpy(), hf[k].numpy(), atol=1e-4, rtol=1e-4)


def test_windows_are_in_the_centre_frames_canonical_frame_and_mask_what_is_absent(windowed):
    _, dm, enc, _ = windowed
    P = enc.num_points
    a, w = _frame_inputs(10, P, seed=1)
    vis = w > 0
    g = torch.Generator().manual_seed(2)
    R = torch.linalg.qr(torch.randn(10, 3, 3, generator=g, dtype=torch.float64))[0]
    t = torch.randn(10, 3, generator=g, dtype=torch.float64)
    seg = torch.tensor([0] * 6 + [1] * 4)
    frames = torch.tensor([0, 5, 6, 9])
    x, m = enc.windows(a, vis, R, t, frames, seg)
    O = enc.offsets.numel()
    x, m = x.reshape(4, O, P, 3), m.reshape(4, O, P, 3)[..., 0]
    for b, i in enumerate(frames.tolist()):
        for k, o in enumerate(enc.offsets.tolist()):
            j = i + o
            inside = 0 <= j < 10 and seg[j] == seg[i]
            if not inside:
                assert not m[b, k].any() and (x[b, k] == 0).all()
                continue
            np.testing.assert_array_equal(m[b, k].numpy(), vis[j].numpy())
            want = (a[j] - t[i]) @ R[i]
            np.testing.assert_allclose(x[b, k][vis[j]].numpy(), want[vis[j]].numpy(), atol=1e-12)
            assert (x[b, k][~vis[j]] == 0).all()


def test_window_encoder_is_saved_beside_the_per_frame_one_and_fits_a_clip(windowed, clip_sim):
    path, dm, enc, rec = windowed
    assert rec["frames"] > 0 and rec["seconds"] > 0 and rec["offsets"] == [-4, -2, 0, 2, 4]
    back = DogModel.load(path)
    assert dog_encoder(back) is not None
    w2 = window_encoder(back)
    assert w2 is not None and w2.net.config() == enc.net.config() and w2.fps == FPS
    X, C = clip_sim.joints, clip_sim.confidence
    r0 = fit_to_joints(dm, X, C, init="window_encoder", refine=0)
    rb = fit_to_joints(back, X, C, init="window_encoder", refine=0)
    np.testing.assert_allclose(r0.joints, rb.joints, atol=1e-9)
    assert r0.joints.shape == clip_sim.truth.shape and np.isfinite(r0.joints).all()
    r3 = fit_to_joints(dm, X, C, init="window_encoder", refine=3, encoder_starts=0)
    assert r3.objective.mean() < r0.objective.mean()
    # the window encoder's start differs from the per-frame encoder's: it reads the neighbours
    rf = fit_to_joints(dm, X, C, init="encoder", refine=0)
    assert not np.allclose(rf.joints, r0.joints)


def test_whole_clip_fit_from_the_window_encoder_with_its_targets(windowed, clip_sim):
    """With ``replace_fraction=1`` the hidden leaves' features end exactly at the window encoder's targets;
    the seen leaves are fitted as without targets."""
    _, dm, _, _ = windowed
    X, C = clip_sim.joints, clip_sim.confidence
    assert clip_sim.occluded.any()
    wt = WindowEncoderTargets(weight=10.0, replace_fraction=1.0)
    so = {"fps": FPS, "dynamics_weight": 0.0, "start": "window_encoder", "start_refine": 0, "iters": 2,
          "hidden_prior": wt}
    r = fit_to_joints(dm, X, C, sequence=True, sequence_options=so)
    assert r.joints.shape == clip_sim.truth.shape and np.isfinite(r.joints).all()
    tg = wt._cache[1] if wt._cache is not None else {}
    assert tg, "the clip hides a leg: there must be targets"
    feats = torch.as_tensor(r.features)
    for rows, cols, mu in tg.values():
        np.testing.assert_allclose(feats[rows][:, cols].numpy(), mu.numpy(), atol=1e-6)
    half = fit_to_joints(dm, X, C, sequence=True, sequence_options={**so, "hidden_prior": WindowEncoderTargets()})
    assert np.isfinite(half.joints).all() and not np.allclose(half.joints, r.joints)


def test_window_encoder_errors(tiny_model, windowed, clip_sim, gait_clips):
    X, C = clip_sim.joints, clip_sim.confidence
    with pytest.raises(ValueError, match="window encoder"):
        fit_to_joints(tiny_model, X, C, init="window_encoder", refine=0)
    _, dm, _, _ = windowed
    with pytest.raises(ValueError, match="20 fps, the clip is at 30"):
        fit_to_joints(dm, X, C, sequence=True, sequence_options={"fps": 30.0, "dynamics_weight": 0.0,
                                                                 "start": "window_encoder"})
    with pytest.raises(ValueError, match="belong to the whole-clip fit"):  # not silently smoothed per frame
        fit_to_joints(dm, X, C, sequence=True, sequence_options={"fps": FPS, "start": "window_encoder"})
    with pytest.raises(ValueError, match="contain 0"):
        WindowTrainOptions(offsets=(-2, 2))
    with pytest.raises(ValueError, match="per-frame dog encoder"):
        train_window_encoder(tiny_model, gait_clips[:1], fps=FPS, steps=1)
    with pytest.raises(ValueError, match="cannot be resampled"):
        train_window_encoder(dm, gait_clips[:1], fps=30.0, steps=1, attach=False)
    with pytest.raises(ValueError, match="weight"):
        WindowEncoderTargets(weight=0)


# ---------------------------------------------------------------------------------------------- completion
@pytest.fixture(scope="module")
def completed(tiny_model, gait_clips, tmp_path_factory):
    """A copy of the tiny model with a small completion network, saved and loaded back."""
    from estimators.completion import train_completion

    path = tmp_path_factory.mktemp("comp") / "comp.safetensors"
    tiny_model.save(path)
    dm = DogModel.load(path)
    comp, rec = train_completion(dm, gait_clips[:4], fps=FPS, offsets=(-4, -2, 0, 2, 4), hidden=(64, 64), draws=2,
                                 steps=150, batch=64)
    dm.save(path)
    return path, DogModel.load(path), comp, rec


def test_completion_is_saved_and_fills_only_the_missing_points(completed, clip_sim):
    from estimators.completion import complete_clip, completion
    from estimators.fit_options import FitOptions

    path, dm, comp, rec = completed
    assert rec["frames"] > 0 and rec["train_mpjpe_mm"] > 0
    c2 = completion(DogModel.load(path))
    assert c2 is not None and c2.net.config() == comp.net.config()
    X, C = clip_sim.joints, clip_sim.confidence
    X2, C2, n = complete_clip(dm, X, C, 0.3, FitOptions(), FPS)
    miss = ~np.isfinite(X).all(-1)
    assert n == int(miss.sum()) > 0 and np.isfinite(X2).all()
    np.testing.assert_array_equal(X2[~miss], X[~miss])
    np.testing.assert_array_equal(C2[~miss], C[~miss])
    assert (C2[miss] == 0.3).all()
    # trained on the gait clips' poses: the filled points are nearer the truth than the model's mean pose
    # placed at the frame (the untrained network's answer)
    w = torch.as_tensor(np.where(miss, 0.0, C))
    R, t = comp.alignments(torch.as_tensor(np.nan_to_num(X)), w, U_AXIS, up_rotation(U_AXIS),
                           torch.full((3,), 0.015, dtype=torch.float64))
    base = (comp.template[:X.shape[1]] @ R.transpose(1, 2) + t[:, None]).numpy()
    args = (torch.as_tensor(np.nan_to_num(X)), w, U_AXIS, up_rotation(U_AXIS), torch.full((3,), 0.015, dtype=torch.float64))
    p1, ok1 = comp.predict(*args)
    p2, ok2 = comp.predict(*args, chunk=7)  # a long clip in pieces: the same points
    np.testing.assert_allclose(p1.numpy(), p2.numpy(), atol=1e-6)
    assert torch.equal(ok1, ok2)
    err = np.linalg.norm(X2[miss] - clip_sim.truth[miss], axis=-1).mean()
    assert err < 0.8 * np.linalg.norm(base[miss] - clip_sim.truth[miss], axis=-1).mean()
    # a frame with fewer than 3 visible points is left missing (no alignment to complete it from)
    Xd, Cd = X.copy(), C.copy()
    Xd[5, 2:] = np.nan
    Cd[5, 2:] = 0.0
    X3, _, _ = complete_clip(dm, Xd, Cd, 0.3, FitOptions(), FPS)
    assert np.isnan(X3[5, 2:]).all() and np.isfinite(X3[6]).all()


def test_completion_weight_decay_shrinks_the_weights_and_is_recorded(tiny_model, gait_clips):
    from estimators.completion import CompletionOptions, train_completion

    kw = dict(fps=FPS, offsets=(-2, 0, 2), hidden=(32,), draws=1, steps=60, batch=32, attach=False)
    plain, _ = train_completion(tiny_model, gait_clips[:2], **kw)
    decayed, _ = train_completion(tiny_model, gait_clips[:2], weight_decay=5.0, **kw)
    norm = [float(sum(p.detach().norm() ** 2 for n, p in c.net.named_parameters() if n.endswith("weight")))
            for c in (plain, decayed)]
    assert norm[1] < norm[0]  # the same seed and samples: only the decay differs
    assert decayed.net.extra["training"]["weight_decay"] == 5.0 and plain.net.extra["training"]["weight_decay"] == 0
    with pytest.raises(ValueError, match="weight_decay"):
        CompletionOptions(weight_decay=-1.0)


@pytest.mark.parametrize(("bad", "match"), [
    (dict(hidden=()), r"CompletionOptions\.hidden must be .* got \(\)"), (dict(hidden=(-1,)), r"hidden .* got \(-1,\)"),
    (dict(hidden=(64, 0)), "hidden must be"), (dict(hidden=(64.5,)), "hidden must be"),
    (dict(offsets=(0, 1.6, -1.2)), r"offsets must be distinct integers containing 0, got \(0, 1\.6, -1\.2\)"),
    (dict(offsets=(0, True)), "offsets must be"), (dict(offsets=(0, "1")), "offsets must be"),
    (dict(draws=1.5), "draws must be an integer >= 1, got 1.5"), (dict(steps=True), "steps must be an integer"),
    (dict(standardise="no"), "standardise must be True or False, got 'no'"), (dict(standardise=0), "standardise"),
    (dict(fps=0.0), "fps must be a finite number > 0, got 0.0"), (dict(lr=float("nan")), r"\.lr must be .* got nan"),
])
def test_completion_options_refuse_bad_values(bad, match):
    """Each bad field is a ValueError naming it and its value (they passed, or offsets were truncated to ints)."""
    from estimators.completion import POINTS_OPTIONS, CompletionOptions

    assert CompletionOptions().standardise is True and POINTS_OPTIONS.weight_decay == 1.0  # the defaults stay valid
    CompletionOptions(offsets=np.arange(-2, 3), hidden=[np.int64(8)], draws=np.int64(2))
    with pytest.raises(ValueError, match=match):
        CompletionOptions(**bad)


def test_per_frame_fit_with_completion_fills_the_input_first(completed, clip_sim, tiny_model):
    _, dm, _, _ = completed
    X, C = clip_sim.joints, clip_sim.confidence
    kw = dict(starts=1, hypotheses=1, fine_iter=2, candidates=4)
    plain = fit_to_joints(dm, X, C, **kw)
    comp = fit_to_joints(dm, X, C, completion=1.0, **kw)
    miss = ~np.isfinite(X).all(-1)
    assert comp.timings["completed_points"] == miss.sum() > 0 and "completed_points" not in plain.timings
    assert np.isfinite(comp.joints).all() and not np.allclose(plain.joints, comp.joints)
    assert (comp.weights[miss] > 0).all()  # the filled points are fitted as seen ones
    with pytest.raises(ValueError, match="completion network"):
        fit_to_joints(tiny_model, X, C, completion=1.0, **kw)
    with pytest.raises(ValueError, match="sequence_options completion"):
        fit_to_joints(dm, X, C, completion=1.0, sequence=True, dynamics=False, **kw)
    for k, v in (("completion", 1.0), ("temporal_filter", 1.0), ("input_median", 3)):  # not ignored by the whole clip
        with pytest.raises(ValueError, match="belong to the per-frame fit"):
            fit_to_joints(dm, X, C, sequence=True, sequence_options={"fps": FPS, "dynamics_weight": 0.0}, **{k: v})


def test_whole_clip_fit_with_completion(completed, clip_sim, tiny_model):
    _, dm, _, _ = completed
    X, C = clip_sim.joints, clip_sim.confidence
    so = {"fps": FPS, "dynamics_weight": 0.0, "iters": 2}
    plain = fit_to_joints(dm, X, C, sequence=True, sequence_options={**so, "completion": 0.0})
    comp = fit_to_joints(dm, X, C, sequence=True, sequence_options={**so, "completion": 0.3})
    assert np.isfinite(comp.joints).all() and comp.timings["completed_points"] > 0
    assert plain.timings["completed_points"] == 0 and not np.allclose(plain.joints, comp.joints)
    # by default (completion None) a model file with a completion network of the clip's frame rate uses it
    auto = fit_to_joints(dm, X, C, sequence=True, sequence_options=so)
    assert auto.timings["completed_points"] == comp.timings["completed_points"]
    none = fit_to_joints(tiny_model, X, C, sequence=True, sequence_options=so)  # no network: off
    assert none.timings["completed_points"] == 0
    with pytest.raises(ValueError, match="belong to the whole-clip fit"):  # not ignored by the smoothing path
        fit_to_joints(dm, X, C, sequence=True, sequence_options={"fps": FPS, "completion": 0.3})
    no_conf = fit_to_joints(dm, X, sequence=True, sequence_options={**so, "completion": 0.3})  # NaN = missing
    assert no_conf.timings["completed_points"] == comp.timings["completed_points"]
    with pytest.raises(ValueError, match="completion network"):
        fit_to_joints(tiny_model, X, C, sequence=True, sequence_options={**so, "completion": 0.3})
    with pytest.raises(ValueError, match="completion must be"):
        fit_to_joints(dm, X, C, sequence=True, sequence_options={**so, "completion": -1.0})
    with pytest.raises(ValueError, match="20 fps, the clip is at 30"):
        fit_to_joints(dm, X, C, sequence=True, sequence_options={**so, "fps": 30.0, "completion": 0.3})



def test_cli_fit_with_completion(completed, clip_sim, tmp_path, capsys):
    from estimators.cli import main

    path, _, _, _ = completed
    npz = tmp_path / "kp.npz"
    np.savez(npz, joints=clip_sim.joints, confidence=clip_sim.confidence)
    out = tmp_path / "fit.npz"
    assert main(["fit", "--model", str(path), "--joints", str(npz), "--out", str(out), "--completion", "--fps", "20",
                 "--sequence-options", '{"iters": 2}', "--threads", "1"]) == 0
    assert "fitted" in capsys.readouterr().out
    with np.load(out) as f:
        assert np.isfinite(f["joints"]).all() and f["joints"].shape == clip_sim.truth.shape
