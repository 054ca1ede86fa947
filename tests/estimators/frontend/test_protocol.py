"""Frontend adapters: network, constant, precomputed file, noisy oracle; the end-to-end scorer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.frontend.camera import PinholeCamera
from estimators.frontend.crop import crop_transform
from estimators.frontend.encoding import encode_joints
from estimators.frontend.evaluate import evaluate_frontend, score_joints, synthetic_truth
from estimators.frontend.hourglass import HourglassConfig, StackedHourglass
from estimators.frontend.protocol import (
    ConstantFrontend,
    Frontend,
    HourglassFrontend,
    NoisyOracleFrontend,
    PrecomputedFrontend,
    mann_limbs,
)
from estimators.frontend.render import BodyModel
from estimators.frontend.synthetic import PosePool, SyntheticRGBD


def toy_pool(n: int = 6) -> PosePool:
    """A stick 'animal' of 5 points in a Y-up world."""
    rng = np.random.default_rng(0)
    base = np.array([[0, 0.5, 0], [0.3, 0.5, 0], [-0.3, 0.5, 0], [0.3, 0.0, 0.1], [-0.3, 0.0, -0.1]], float)
    pos = base[None] + rng.normal(scale=0.02, size=(n, 5, 3))
    parents = np.array([-1, 0, 0, 1, 2])
    body = BodyModel.from_parents(parents, radius=0.06)
    return PosePool(pos, ("root", "front", "back", "fpaw", "bpaw"), parents, body)


@pytest.fixture(scope="module")
def toy_data() -> SyntheticRGBD:
    return SyntheticRGBD(toy_pool())


def test_adapters_satisfy_the_protocol(toy_data):
    net = StackedHourglass(HourglassConfig(num_joints=5, num_stacks=1, depth=2, width=16))
    truth = toy_data.label_joints(pose_index=np.arange(6), seed=0)
    for f in [
        HourglassFrontend(net, toy_data.label_names),
        ConstantFrontend(np.full((5, 3), 128.0)),
        PrecomputedFrontend(truth),
        NoisyOracleFrontend(truth, occlusion_rate=0.0),
    ]:
        assert isinstance(f, Frontend)


def test_hourglass_frontend_output(toy_data):
    torch.manual_seed(0)
    net = StackedHourglass(HourglassConfig(num_joints=5, num_stacks=1, depth=2, width=16))
    frames = toy_data.render(pose_index=[0, 1, 2], seed=1)
    out = HourglassFrontend(net, toy_data.label_names, batch_size=2).predict(frames.rgbd, frames.mask, toy_data.camera)
    assert out.joints.shape == (3, 5, 3) and out.confidence.shape == (3, 5)
    assert np.isfinite(out.joints).all() and ((out.confidence >= 0) & (out.confidence <= 1)).all()
    assert (out.joints[..., 2] > 0).all()
    single = HourglassFrontend(net).predict(frames.rgbd[0], frames.mask[0], toy_data.camera)
    assert np.allclose(single.joints[0], out.joints[0], atol=1e-6)
    with pytest.raises(ValueError, match="camera"):
        HourglassFrontend(net).predict(frames.rgbd, frames.mask, PinholeCamera(width=64, height=64))
    with pytest.raises(ValueError, match="empty"):
        HourglassFrontend(net).predict(frames.rgbd, np.zeros_like(frames.mask), toy_data.camera)


def test_constant_frontend_with_true_target_recovers_the_truth(toy_data):
    frames = toy_data.render(pose_index=[3], seed=2)
    t = crop_transform(frames.mask)
    j256 = encode_joints(frames.joints, t, toy_data.camera).joints[0]
    out = ConstantFrontend(j256).predict(frames.rgbd, frames.mask, toy_data.camera)
    assert np.allclose(out.joints, frames.joints, atol=1e-9)


def test_precomputed_file_round_trip_and_lookup(tmp_path):
    rng = np.random.default_rng(1)
    joints = rng.normal(size=(4, 5, 3))
    joints[2, 1] = np.nan
    conf = rng.uniform(size=(4, 5))
    f = PrecomputedFrontend(joints, conf, ("a", "b", "c", "d", "e"))
    assert f.confidence[2, 1] == 0.0
    path = tmp_path / "joints.npz"
    f.save(path)
    g = PrecomputedFrontend.from_file(path)
    assert g.joint_names == f.joint_names
    out = g.predict(np.zeros((2, 8, 8, 4)), np.ones((2, 8, 8), bool), PinholeCamera(), frames=[2, 0])
    assert np.array_equal(out.joints, f.joints[[2, 0]], equal_nan=True)
    assert np.array_equal(out.confidence, f.confidence[[2, 0]])
    with pytest.raises(ValueError, match="frames"):
        g.predict(np.zeros((2, 8, 8, 4)), np.ones((2, 8, 8), bool), PinholeCamera())
    with pytest.raises(ValueError, match="within"):
        PrecomputedFrontend(joints, conf * 2)
    np.savez(tmp_path / "bad.npz", other=np.zeros(3))
    with pytest.raises(ValueError, match="no 'joints'"):
        PrecomputedFrontend.from_file(tmp_path / "bad.npz")


def test_noisy_oracle_statistics():
    names = (
        "Hips LeftShoulder LeftArm LeftForeArm LeftHand RightShoulder RightArm RightForeArm RightHand "
        "LeftUpLeg LeftLeg LeftFoot RightUpLeg RightLeg RightFoot LeftHandSite"
    ).split()
    limbs = mann_limbs(names)
    assert limbs["front_left_leg"] == (1, 2, 3, 4, 15)
    n, j = 3000, len(names)
    truth = np.random.default_rng(2).normal(size=(n, j, 3))
    rgbd, mask = np.zeros((1, 4, 4, 4)), np.ones((1, 4, 4), bool)
    cam = PinholeCamera()

    def run(oracle):
        outs = [oracle.predict(np.repeat(rgbd, 500, 0), np.repeat(mask, 500, 0), cam, frames=np.arange(s, s + 500)) for s in range(0, n, 500)]
        return np.concatenate([o.joints for o in outs]), np.concatenate([o.confidence for o in outs])

    gauss, _ = run(NoisyOracleFrontend(truth, limbs, outlier_rate=0.0, occlusion_rate=0.0, seed=3))
    std = (gauss - truth).reshape(-1, 3).std(0)
    assert np.allclose(std, [0.02, 0.02, 0.04], rtol=0.03)
    noisy, conf = run(NoisyOracleFrontend(truth, limbs, seed=3))
    missing = ~np.isfinite(noisy).all(-1)
    assert np.array_equal(missing, conf == 0)
    frames_missing = missing.any(-1)
    assert abs(frames_missing.mean() - 0.3) < 0.03
    for k in np.flatnonzero(frames_missing)[:50]:
        assert any(set(np.flatnonzero(missing[k])) == set(v) for v in limbs.values())
    # outliers: the same Gaussian draws plus, for 5 % of joints, a jump of 100..300 mm
    jump = np.linalg.norm(noisy - gauss, axis=-1)[~missing]
    moved = jump > 1e-12
    assert abs(moved.mean() - 0.05) < 0.005
    assert jump[moved].min() >= 0.1 - 1e-9 and jump[moved].max() <= 0.3 + 1e-9
    again, _ = run(NoisyOracleFrontend(truth, limbs, seed=3))
    assert np.array_equal(again, noisy, equal_nan=True)  # a frame's errors depend on (seed, frame) only
    with pytest.raises(ValueError, match="limbs"):
        NoisyOracleFrontend(truth)


def test_end_to_end_scores_the_oracle(toy_data):
    idx = np.arange(6)
    truth = synthetic_truth(toy_data, idx, seed=4, batch_size=4)
    exact = evaluate_frontend(PrecomputedFrontend(truth), toy_data, idx, seed=4, batch_size=4)
    assert exact.scores.mpjpe_mm < 1e-9 and np.allclose(exact.truth, truth)
    oracle = NoisyOracleFrontend(truth, outlier_rate=0.0, occlusion_rate=0.0, sigma_xy=0.01, sigma_z=0.01)
    ev = evaluate_frontend(oracle, toy_data, idx, seed=4, batch_size=4, fit=lambda j, c: truth + 0.001)
    assert 5 < ev.scores.mpjpe_mm < 30
    assert np.isclose(ev.fitted_scores.mpjpe_mm, 1000 * np.sqrt(3) * 0.001)
    with pytest.raises(ValueError, match="fit returned"):
        evaluate_frontend(oracle, toy_data, idx, seed=4, batch_size=4, fit=lambda j, c: j[:, :2])


def test_score_joints_counts_missing_joints():
    truth = np.zeros((2, 3, 3))
    pred = truth + [0.0, 0.0, 0.01]
    pred[1, 2] = np.nan
    s = score_joints(pred, truth)
    assert np.isclose(s.mpjpe_mm, 10.0) and np.isclose(s.missing_fraction, 1 / 6)
    assert np.isclose(s.root_relative_mm, 0.0)
    with pytest.raises(ValueError, match="no finite"):
        score_joints(np.full((1, 2, 3), np.nan), np.zeros((1, 2, 3)))


def test_constant_frontend_at_observed_depth(toy_data):
    frames = toy_data.render(pose_index=[0, 4], seed=6)
    j256 = np.full((5, 3), 128.0)
    out = ConstantFrontend(j256, root_offset=0.1).predict(frames.rgbd, frames.mask, toy_data.camera)
    for k in range(2):
        observed = np.median(frames.rgbd[k, ..., 3][frames.mask[k]])
        assert np.isclose(out.joints[k, 0, 2], observed + 0.1)
