"""The pose fitted to target points through the skeleton (estimators.point_refine), the points network
(estimators.completion on raw inputs) and the fit option point_refine."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.dog import DogModel
from estimators.fitting import fit_to_joints
from estimators.point_refine import moved_points, refine_to_points
from skeleton import forward_kinematics
from skeleton.rotations import axis_angle_to_matrix

FPS = 20.0  # the procedural gait clips' frame rate


def _pose(tiny_model, gait_clips, T: int = 6):
    m = gait_clips[4]
    R = torch.tensor(m.rotations[:T])
    root = torch.tensor(m.root_translation[:T])
    return tiny_model.skeleton, R, root


def _points(sk, R, root):
    return forward_kinematics(sk, R, root, include_end_sites=True)


def test_moved_points_are_the_descendants():
    parents = np.array([-1, 0, 1, 0])  # 0 -> 1 -> 2, 0 -> 3; an end site below 2
    m = moved_points(parents, np.array([2]), 5).numpy()
    assert m.shape == (4, 5)
    np.testing.assert_array_equal(m[0], [False, True, True, True, True])
    np.testing.assert_array_equal(m[1], [False, False, True, False, True])
    np.testing.assert_array_equal(m[2], [False, False, False, False, True])
    assert not m[3].any()


def test_refinement_reaches_targets_of_the_skeleton_and_keeps_bone_lengths(tiny_model, gait_clips):
    sk, R, root = _pose(tiny_model, gait_clips)
    truth = _points(sk, R, root)
    g = torch.Generator().manual_seed(0)
    R0 = R @ axis_angle_to_matrix(0.15 * torch.randn(R.shape[:-2] + (3,), generator=g, dtype=R.dtype))
    root0 = root + 0.03 * torch.randn(root.shape, generator=g, dtype=root.dtype)
    w = torch.ones(truth.shape[:2], dtype=R.dtype)
    e0 = (_points(sk, R0, root0) - truth).norm(dim=-1).mean()
    R1, root1 = refine_to_points(sk, R0, root0, truth, w, prior=float("inf"), iters=8)
    e1 = (_points(sk, R1, root1) - truth).norm(dim=-1).mean()
    assert float(e1) < 0.01 * float(e0)
    # still rotations: orthonormal, determinant 1 (so the bone lengths are the skeleton's)
    eye = torch.eye(3, dtype=R.dtype).expand_as(R1)
    assert torch.allclose(R1.mT @ R1, eye, atol=1e-9) and torch.allclose(torch.linalg.det(R1), torch.ones(()).double())
    # a strong prior keeps the start; frames without a positive weight are the start exactly
    R2, _ = refine_to_points(sk, R0, root0, truth, w, prior=1e-4, iters=3)
    assert (R2 - R0).abs().max() < 1e-3
    w0 = w.clone()
    w0[2] = 0.0
    R3, root3 = refine_to_points(sk, R0, root0, truth, w0, prior=float("inf"), iters=3)
    assert torch.equal(R3[2], R0[2]) and torch.equal(root3[2], root0[2]) and not torch.equal(R3[1], R0[1])
    # a step is kept only where it lowers the frame's objective: never worse than the start
    far = truth + 0.5 * torch.randn(truth.shape, generator=g, dtype=truth.dtype)
    R4, root4 = refine_to_points(sk, R0, root0, far, w, prior=0.2, iters=2)
    assert ((_points(sk, R4, root4) - far).norm(dim=-1).mean(1) <= (_points(sk, R0, root0) - far).norm(dim=-1).mean(1)
            + 1e-9).all()


def test_refinement_errors(tiny_model, gait_clips):
    sk, R, root = _pose(tiny_model, gait_clips)
    truth = _points(sk, R, root)
    w = torch.ones(truth.shape[:2], dtype=R.dtype)
    with pytest.raises(ValueError, match="do not match"):
        refine_to_points(sk, R, root, truth[:, :5], w)
    with pytest.raises(ValueError, match="prior must be > 0"):
        refine_to_points(sk, R, root, truth, w, prior=0.0)


@pytest.fixture(scope="module")
def with_points(tiny_encoded, gait_clips, tmp_path_factory):
    """A copy of the tiny model with a small encoder, completion network and points network, saved, loaded."""
    from estimators.completion import train_completion, train_points

    path, dm = tiny_encoded(tmp_path_factory.mktemp("pts"))
    small = dict(fps=FPS, offsets=(-4, -2, 0, 2, 4), hidden=(64, 64), draws=2, steps=150, batch=64)
    train_completion(dm, gait_clips[:4], **small)
    net, rec = train_points(dm, gait_clips[:4], **small)
    dm.save(path)
    return path, DogModel.load(path), net, rec


def test_points_network_is_trained_with_weight_decay_and_saved_beside_the_completion(with_points):
    from estimators.completion import POINTS_OPTIONS, completion, points_network

    path, dm, net, rec = with_points
    pn, cn = points_network(dm), completion(dm)
    assert pn is not None and cn is not None and rec["train_mpjpe_mm"] > 0
    assert pn.net.extra["training"]["weight_decay"] == POINTS_OPTIONS.weight_decay > 0
    assert cn.net.extra["training"]["weight_decay"] == 0.0
    assert pn.net.extra["standardise"] is True and cn.net.extra["standardise"] is True
    assert not torch.equal(pn.net.state_dict()["net.0.weight"], cn.net.state_dict()["net.0.weight"])


def test_fit_with_point_refine_moves_the_pose_onto_the_networks_points(with_points, clip_sim, tiny_model):
    _, dm, _, _ = with_points
    X, C = clip_sim.joints, clip_sim.confidence
    kw = dict(init="encoder", refine=0, input_median=3, completion=1.0, temporal_filter=1.0)
    base = fit_to_joints(dm, X, C, **kw)
    ref = fit_to_joints(dm, X, C, point_refine=2, **kw)
    assert np.isfinite(ref.joints).all() and "point_refine" in ref.timings and "point_refine" not in base.timings
    assert not np.allclose(ref.joints, base.joints)
    np.testing.assert_array_equal(ref.map_joints, base.map_joints)  # the encoder's hypothesis is kept
    np.testing.assert_array_equal(ref.features, base.features)
    # a pose of the skeleton: the joints are forward kinematics of the reported rotations and root
    fk = forward_kinematics(ref.skeleton, torch.as_tensor(ref.local_rotations), torch.as_tensor(ref.root_translation),
                            include_end_sites=True).numpy()
    np.testing.assert_allclose(fk, ref.joints, atol=1e-9)
    with pytest.raises(ValueError, match="points network"):
        fit_to_joints(tiny_model, X, C, point_refine=1, starts=1, hypotheses=1, fine_iter=1, candidates=4)
    with pytest.raises(ValueError, match="belong to the per-frame fit"):
        fit_to_joints(dm, X, C, point_refine=1, sequence=True, sequence_options={"fps": FPS, "dynamics_weight": 0.0})
    with pytest.raises(ValueError, match="point_refine must be an integer"):
        fit_to_joints(dm, X, C, point_refine=1.5, **kw)


def test_cli_points_network_errors(with_points, capsys):
    from estimators.cli import main

    path, _, _, _ = with_points
    assert main(["train-encoder", str(path), "--points", "--completion"]) == 2
    assert "one at a time" in capsys.readouterr().err
    assert main(["train-encoder", str(path), "--points"]) == 2
    assert "--points needs training clips" in capsys.readouterr().err


def test_cli_trains_the_points_network(with_points, tmp_path, capsys):
    from estimators.cli import main
    from estimators.completion import points_network
    from estimators.dog import procedural_motions
    from skeleton import write_bvh

    path, _, _, _ = with_points
    for i, m in enumerate(procedural_motions(2, duration=1.0, fps=30.0, seed=5)):  # the network reads 30 fps
        write_bvh(tmp_path / f"c{i}.bvh", m)
    out = tmp_path / "out.safetensors"
    assert main(["train-encoder", str(path), "--points", "--clips", str(tmp_path), "--out", str(out),
                 "--completion-steps", "5", "--completion-draws", "1", "--no-progress"]) == 0
    assert "trained the points network" in capsys.readouterr().out
    dm = DogModel.load(out)
    assert points_network(dm) is not None and dm.info["points"]["steps"] == 5


def test_cli_fit_footage_is_the_library_fast_path(with_points, clip_sim, tmp_path, capsys):
    from estimators.cli import main
    from estimators.temporal_filter import FOOTAGE_OPTIONS

    path, dm, _, _ = with_points
    npz = tmp_path / "kp.npz"
    np.savez(npz, joints=clip_sim.joints, confidence=clip_sim.confidence)
    out = tmp_path / "fit.npz"
    assert main(["fit", "--model", str(path), "--joints", str(npz), "--out", str(out), "--footage", "--threads", "1"]) == 0
    assert "fitted" in capsys.readouterr().out
    lib = fit_to_joints(dm, clip_sim.joints, clip_sim.confidence, init="encoder", refine=0, **FOOTAGE_OPTIONS)
    with np.load(out) as f:
        np.testing.assert_allclose(f["joints"], lib.joints, atol=1e-9)
    assert main(["fit", "--model", str(path), "--joints", str(npz), "--out", str(out), "--footage", "--sequence"]) == 2
    assert "--footage is the per-frame fast path" in capsys.readouterr().err
    # a clip at another frame rate than the completion network's is refused (it was read at the wrong rate)
    assert main(["fit", "--model", str(path), "--joints", str(npz), "--out", str(out), "--footage", "--fps", "60"]) == 2
    assert "--footage: the completion network reads frames at 20 fps, the clip is at 60 fps: resample the clip " \
        "(--fps or the joints file)" in capsys.readouterr().err
    fast = tmp_path / "kp60.npz"  # many clips: that clip fails alone
    np.savez(fast, joints=clip_sim.joints, confidence=clip_sim.confidence, fps=60.0)
    assert main(["fit", "--model", str(path), str(fast), "--out-dir", str(tmp_path / "many"), "--scheduler", "serial",
                 "--footage", "--no-progress"]) == 1
    assert "reads frames at 20 fps, the clip is at 60 fps: resample the clip" in capsys.readouterr().err


def test_prediction_of_some_frames_and_the_shared_alignments(with_points, clip_sim):
    from estimators.alignment import up_rotation
    from estimators.completion import completion, points_network

    _, dm, _, _ = with_points
    comp, pts = completion(dm), points_network(dm)
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    X, C = clip_sim.joints, clip_sim.confidence
    w = torch.as_tensor(np.where(np.isfinite(X).all(-1), C, 0.0))
    args = (torch.as_tensor(np.nan_to_num(X)), w, u, up_rotation(u), torch.full((3,), 0.015, dtype=torch.float64))
    full, ok = comp.predict(*args)
    some = torch.zeros(X.shape[0], dtype=torch.bool)
    some[::3] = True
    part, okp = comp.predict(*args, frames=some)
    np.testing.assert_allclose(part[some].numpy(), full[some].numpy(), atol=1e-6)
    assert torch.isnan(part[~some]).all() and not okp[~some].any() and torch.equal(okp[some], ok[some])
    cache: dict = {}
    comp.predict(*args, cache=cache)
    shared, _ = pts.predict(*args, cache=cache)  # the same template: the alignments are reused
    alone, _ = pts.predict(*args)
    assert torch.equal(cache["alignments"][0], pts.template)
    np.testing.assert_allclose(shared.numpy(), alone.numpy(), atol=1e-9)


def test_encoder_path_with_fine_iter_0_is_the_encoder_alone(with_points, clip_sim):
    """``fine_iter`` counts the multi-start's all-latent iterations; the encoder path refines ``refine`` of them,
    so ``fine_iter=0`` must not change its decoder (it raised KeyError 'legs': a root-only decoder was built)."""
    _, dm, _, _ = with_points
    X, C = clip_sim.joints[:6], clip_sim.confidence[:6]
    a = fit_to_joints(dm, X, C, init="encoder", refine=0)
    b = fit_to_joints(dm, X, C, init="encoder", refine=0, fine_iter=0)
    np.testing.assert_array_equal(a.joints, b.joints)
