"""Rotation conversions: against scipy, round trips, singular points, gradients (float64)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from skeleton import rotations as rot

RNG_SEED = 1234


def _random_angles(order: str, n: int, rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi, size=(n, 3))
    if order[0] == order[2]:
        a[:, 1] = rng.uniform(0.0, np.pi, size=n)
    else:
        a[:, 1] = rng.uniform(-np.pi / 2, np.pi / 2, size=n)
    return a


@pytest.mark.parametrize("order", rot.EULER_ORDERS)
def test_euler_matches_scipy_intrinsic(order):
    rng = np.random.default_rng(RNG_SEED)
    a = _random_angles(order, 200, rng)
    ours = rot.euler_to_matrix(torch.from_numpy(a), order).numpy()
    ref = Rotation.from_euler(order, a).as_matrix()  # upper case = intrinsic in scipy
    np.testing.assert_allclose(ours, ref, atol=1e-12)


@pytest.mark.parametrize("order", rot.EULER_ORDERS)
def test_matrix_to_euler_round_trip(order):
    rng = np.random.default_rng(RNG_SEED + 1)
    a = _random_angles(order, 200, rng)
    R = rot.euler_to_matrix(a, order)
    back = rot.matrix_to_euler(R, order)
    np.testing.assert_allclose(back.numpy(), a, atol=1e-10)
    # random matrices (not from our own Euler function) come back to the same matrix
    Rs = torch.from_numpy(Rotation.random(100, random_state=3).as_matrix())
    np.testing.assert_allclose(rot.euler_to_matrix(rot.matrix_to_euler(Rs, order), order).numpy(), Rs.numpy(), atol=1e-12)


@pytest.mark.parametrize("order", rot.EULER_ORDERS)
def test_matrix_to_euler_at_gimbal_lock(order):
    rng = np.random.default_rng(RNG_SEED + 2)
    a = _random_angles(order, 50, rng)
    locks = (np.pi / 2, -np.pi / 2) if order[0] != order[2] else (0.0, np.pi)
    for b in locks:
        a[:, 1] = b
        R = rot.euler_to_matrix(a, order)
        e = rot.matrix_to_euler(R, order)
        assert torch.isfinite(e).all()
        np.testing.assert_allclose(rot.euler_to_matrix(e, order).numpy(), R.numpy(), atol=1e-12)


def _branch_matrices() -> np.ndarray:
    """Rotations covering every branch of matrix_to_quaternion: identity, 180 degrees about each axis
    and about diagonals, near-180, and random."""
    vecs = [np.zeros(3)]
    for axis in np.eye(3):
        vecs += [np.pi * axis, (np.pi - 1e-7) * axis, 2.5 * axis]
    for d in ([1, 1, 0], [1, -1, 1], [0, 1, -1]):
        d = np.array(d, float) / np.linalg.norm(d)
        vecs += [np.pi * d, 3.0 * d]
    m = Rotation.from_rotvec(np.array(vecs)).as_matrix()
    return np.concatenate([m, Rotation.random(200, random_state=5).as_matrix()])


def test_matrix_to_quaternion_all_branches():
    R = _branch_matrices()
    q = rot.matrix_to_quaternion(R).numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(rot.quaternion_to_matrix(q).numpy(), R, atol=1e-12)
    ref = Rotation.from_matrix(R).as_quat(scalar_first=True)
    # same rotation: q == +-ref
    dots = np.abs((q * ref).sum(-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)


def test_axis_angle_round_trip_and_scipy():
    R = _branch_matrices()
    v = rot.matrix_to_axis_angle(R)
    assert (torch.linalg.vector_norm(v, dim=-1) <= np.pi + 1e-12).all()
    np.testing.assert_allclose(rot.axis_angle_to_matrix(v).numpy(), R, atol=1e-10)
    rv = np.random.default_rng(0).normal(size=(100, 3))
    rv *= (np.random.default_rng(1).uniform(0, 3.0, size=(100, 1)) / np.linalg.norm(rv, axis=1, keepdims=True))
    np.testing.assert_allclose(rot.axis_angle_to_matrix(rv).numpy(), Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(Rotation.from_rotvec(rv).as_matrix()).numpy(), rv, atol=1e-10)
    q = rot.axis_angle_to_quaternion(rv)
    np.testing.assert_allclose(rot.quaternion_to_axis_angle(q).numpy(), rv, atol=1e-12)


def test_axis_angle_gradient_at_identity_is_finite_and_correct():
    v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R = rot.axis_angle_to_matrix(v)
    # dR/dv_k at 0 is the skew matrix of e_k: R[2, 1] - R[1, 2] grows like 2 v_x
    (R[2, 1] - R[1, 2]).backward()
    assert torch.isfinite(v.grad).all()
    np.testing.assert_allclose(v.grad.numpy(), [2.0, 0.0, 0.0], atol=1e-12)
    v2 = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(v2)).sum().backward()
    assert torch.isfinite(v2.grad).all()
    np.testing.assert_allclose(v2.grad.numpy(), [1.0, 1.0, 1.0], atol=1e-10)


def test_sixd_round_trip_and_orthonormal():
    R = _branch_matrices()
    np.testing.assert_allclose(rot.sixd_to_matrix(rot.matrix_to_sixd(R)).numpy(), R, atol=1e-14)
    assert rot.matrix_to_sixd(R).shape == (R.shape[0], 6)
    np.testing.assert_array_equal(rot.matrix_to_sixd(R).numpy()[:, :3], R[:, :, 0])  # columns, not rows
    d = torch.from_numpy(np.random.default_rng(7).normal(size=(50, 6)))
    M = rot.sixd_to_matrix(d)
    np.testing.assert_allclose((M.transpose(-1, -2) @ M).numpy(), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(torch.linalg.det(M).numpy(), 1.0, atol=1e-12)


def test_batched_leading_dims_and_dtypes():
    a = torch.randn(2, 3, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    R = rot.euler_to_matrix(a, "ZXY")
    assert R.shape == (2, 3, 4, 3, 3)
    np.testing.assert_allclose(R.reshape(-1, 3, 3).numpy(), rot.euler_to_matrix(a.reshape(-1, 3), "ZXY").numpy())
    assert rot.matrix_to_quaternion(R).shape == (2, 3, 4, 4)
    assert rot.euler_to_matrix(a.float(), "XYZ").dtype == torch.float32
    assert rot.euler_to_matrix(np.zeros(3)).dtype == torch.float64  # numpy is converted


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="Euler order"):
        rot.euler_to_matrix(torch.zeros(3), "XXY")
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        rot.euler_to_matrix(torch.zeros(4))
    with pytest.raises(ValueError, match=r"3, 3"):
        rot.matrix_to_quaternion(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="zero quaternion"):
        rot.quaternion_to_matrix(torch.zeros(4))


def _gradcheck(fn, x):
    return torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-7)


def test_gradcheck_conversions():
    g = torch.Generator().manual_seed(11)
    ang = (torch.rand(4, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0
    for order in ("ZXY", "XYZ", "ZXZ"):
        assert _gradcheck(lambda a, o=order: rot.euler_to_matrix(a, o), ang.clone().requires_grad_())
        R = rot.euler_to_matrix(ang, order).detach().requires_grad_()
        assert _gradcheck(lambda m, o=order: rot.matrix_to_euler(m, o), R)
    q = torch.randn(5, 4, generator=g, dtype=torch.float64).requires_grad_()
    assert _gradcheck(rot.quaternion_to_matrix, q)
    R = rot.quaternion_to_matrix(q).detach()
    # gradcheck perturbs R off the rotation group; every branch formula stays smooth there
    assert _gradcheck(rot.matrix_to_quaternion, R.clone().requires_grad_())
    # near 180 degrees the x, y and z branches are taken (at exactly 180 the sign of q jumps: w = 0)
    near = [[3.1, 0.0, 0.05], [0.0, 3.1, 0.1], [0.02, 0.03, 3.12]]
    R180 = torch.from_numpy(Rotation.from_rotvec(near).as_matrix()).requires_grad_()
    assert _gradcheck(rot.matrix_to_quaternion, R180)
    v = (torch.randn(5, 3, generator=g, dtype=torch.float64)).requires_grad_()
    assert _gradcheck(rot.axis_angle_to_matrix, v)
    assert _gradcheck(rot.axis_angle_to_matrix, torch.zeros(2, 3, dtype=torch.float64).requires_grad_())
    assert _gradcheck(rot.matrix_to_axis_angle, rot.axis_angle_to_matrix(v).detach().requires_grad_())
    d = torch.randn(5, 6, generator=g, dtype=torch.float64).requires_grad_()
    assert _gradcheck(rot.sixd_to_matrix, d)
    assert _gradcheck(rot.matrix_to_sixd, R.clone().requires_grad_())


def test_rotation_between_takes_one_direction_to_the_other():
    from skeleton.rotations import rotation_between

    g = np.random.default_rng(5)
    a = g.standard_normal((50, 3))
    b = g.standard_normal((50, 3))
    b[0], b[1], b[2] = 2.5 * a[0], -a[1], [0.0, 1.0, 0.0]  # parallel, opposite, and a generic pair
    a[2] = [0.0, -1.0, 0.0]  # exactly opposite about an axis
    R = rotation_between(a, b).numpy()
    ua = a / np.linalg.norm(a, axis=-1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=-1, keepdims=True)
    assert np.allclose(np.einsum("nij,nj->ni", R, ua), ub, atol=1e-12)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[0], np.eye(3), atol=1e-12)  # same direction: the identity
    # the smallest such rotation: its angle is the angle between the directions
    ang = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.allclose(ang, np.arccos(np.clip((ua * ub).sum(-1), -1, 1)), atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        rotation_between(np.zeros(2), np.ones(3))

