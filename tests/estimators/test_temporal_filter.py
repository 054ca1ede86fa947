"""The answer filtered over time (estimators.temporal_filter, FitOptions.temporal_filter)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d

from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts, simulate_network
from estimators.temporal_filter import filter_over_time, project_rotations
from skeleton.rotations import axis_angle_to_matrix


def test_the_kernel_keeps_constants_and_lines_and_skips_missing_frames():
    full = torch.arange(20)
    line = torch.stack([2.0 * full.double() + 1.0, -full.double()], -1)
    out = filter_over_time(line, full, 20, 1.0)
    np.testing.assert_allclose(out[4:16], line[4:16], atol=1e-9)  # a symmetric kernel keeps a line inside
    frames = torch.tensor([0, 1, 2, 3, 5, 6, 7, 8, 9])  # frame 4 has no fit: it does not count
    g = torch.Generator().manual_seed(0)
    v = torch.randn(9, 2, 3, generator=g, dtype=torch.float64)
    out = filter_over_time(v, frames, 10, 1.5)
    t = frames.double()
    k = torch.exp(-0.5 * ((t[:, None] - t[None]) / 1.5) ** 2) * ((t[:, None] - t[None]).abs() <= 6)
    want = torch.einsum("ij,jab->iab", k / k.sum(1, keepdim=True), v)
    np.testing.assert_allclose(out, want, atol=1e-12)
    const = torch.full((9, 2), 3.0, dtype=torch.float64)
    np.testing.assert_allclose(filter_over_time(const, frames, 10, 1.5), const, atol=1e-12)
    assert filter_over_time(v, frames, 10, 0.0) is v
    with pytest.raises(ValueError, match="sigma"):
        filter_over_time(v, frames, 10, -1.0)
    with pytest.raises(ValueError, match="frames"):
        filter_over_time(v, frames[:3], 10, 1.0)


def test_projected_rotations_are_rotations_and_keep_rotations():
    g = torch.Generator().manual_seed(1)
    R = axis_angle_to_matrix(torch.randn(20, 3, generator=g, dtype=torch.float64))
    np.testing.assert_allclose(project_rotations(R), R, atol=1e-10)
    M = R + 0.2 * torch.randn(20, 3, 3, generator=g, dtype=torch.float64)
    Q = project_rotations(M)
    np.testing.assert_allclose(Q @ Q.transpose(-1, -2), torch.eye(3).expand(20, 3, 3), atol=1e-10)
    np.testing.assert_allclose(torch.linalg.det(Q), torch.ones(20, dtype=torch.float64), atol=1e-10)


def test_fit_with_the_filter_is_a_smoother_valid_pose(tiny_model, gait_clips):
    sk = tiny_model.skeleton
    truth = gait_clips[4].positions(include_end_sites=True)[:24]
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(truth, pp, "default", seed=2)
    kw = dict(options=None, starts=1, hypotheses=1, fine_iter=3, candidates=4)
    raw = fit_to_joints(tiny_model, sim.joints, sim.confidence, **kw)
    filt = fit_to_joints(tiny_model, sim.joints, sim.confidence, temporal_filter=1.5, **kw)
    assert filt.joints.shape == raw.joints.shape and np.isfinite(filt.joints).all()
    def jitter(j):  # mean second difference of the joints (the true motion's included)
        return float(np.linalg.norm(np.diff(j, 2, axis=0), axis=-1).mean())

    assert jitter(filt.joints) < 0.7 * jitter(raw.joints)
    # about what a Gaussian filter of the joints themselves does (which is no valid pose); these fast
    # procedural gaits at 20 fps lose to any filter of 1.5 frames, as the filtered truth does (31 mm)
    err = lambda j: float(np.linalg.norm(j - sim.truth, axis=-1).mean())  # noqa: E731
    assert err(filt.joints) < 1.25 * err(gaussian_filter1d(raw.joints, 1.5, axis=0, mode="nearest"))
    # a valid pose of the skeleton: the bone lengths are the skeleton's, the rotations orthonormal
    parents = np.asarray(sk.parents)
    bones = np.linalg.norm(filt.joints[:, 1:sk.num_joints] - filt.joints[:, parents[1:]], axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(sk.bone_lengths()[1:], bones.shape), rtol=1e-6, atol=1e-9)
    R = filt.rotation
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(filt.joints, filt.map_joints, atol=1e-9)  # one hypothesis: the same pose
    for k, v in raw.latents.items():
        assert filt.latents[k].shape == v.shape and not np.allclose(filt.latents[k], v)
    with pytest.raises(ValueError, match="temporal_filter"):
        fit_to_joints(tiny_model, sim.joints, sim.confidence, temporal_filter=float("nan"), **kw)


def test_the_running_median_drops_a_single_frame_outlier_and_keeps_missing_points():
    from estimators.temporal_filter import median_over_time

    T = 12
    X = np.zeros((T, 2, 3))
    X[:, 0, 0] = 0.01 * np.arange(T)  # a steady motion
    X[:, 1, 1] = 0.5
    X[6, 1] = [0.3, 0.9, -0.2]  # an outlier
    X[3, 0] = np.nan  # missing: stays missing, its neighbours use the frames around it
    out = median_over_time(X, 3)
    assert np.isnan(out[3, 0]).all() and np.isfinite(np.delete(out[:, 0], 3, axis=0)).all()
    np.testing.assert_allclose(out[:, 1], np.broadcast_to([0.0, 0.5, 0.0], (T, 3)))
    keep = [k for k in range(1, T - 1) if k not in (2, 3, 4)]
    np.testing.assert_allclose(out[keep, 0], X[keep, 0])
    assert median_over_time(X, 1) is X
    for bad in (2, -1, True, 2.5):
        with pytest.raises(ValueError, match="odd"):
            median_over_time(X, bad)


def test_fit_with_the_input_median(tiny_model, gait_clips):
    sk = tiny_model.skeleton
    truth = gait_clips[4].positions(include_end_sites=True)[:16]
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(truth, pp, "default", seed=3)
    kw = dict(starts=1, hypotheses=1, fine_iter=2, candidates=4)
    raw = fit_to_joints(tiny_model, sim.joints, sim.confidence, **kw)
    med = fit_to_joints(tiny_model, sim.joints, sim.confidence, input_median=3, **kw)
    assert np.isfinite(med.joints).all() and not np.allclose(med.joints, raw.joints)
    with pytest.raises(ValueError, match="input_median"):
        fit_to_joints(tiny_model, sim.joints, sim.confidence, input_median=4, **kw)
