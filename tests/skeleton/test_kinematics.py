"""Forward kinematics: the MANN npz oracle, scipy composition, batching, gradients; Skeleton/Motion checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from skeleton import Motion, Skeleton, forward_kinematics, read_bvh
from skeleton.dogs import rgbd_dog_skeleton
from skeleton.rotations import TAIT_BRYAN_ORDERS, euler_to_matrix
from tests.conftest import require_data

ORACLE_CLIPS = ("D1_001_KAN01_001", "D1_003_KAN01_001", "D1_004_KAN01_001", "D1_005_KAN01_001", "D1_006_KAN01_001")


@pytest.mark.parametrize("clip", ORACLE_CLIPS)
def test_fk_matches_mann_npz_oracle(clip):
    npz_dir = require_data("mann-dog-npz")
    bvh = [p for p in require_data("mann-dog").glob(f"*/{clip}.bvh")]
    assert len(bvh) == 1
    motion = read_bvh(bvh[0], unit="cm")
    with np.load(npz_dir / f"{clip}.npz") as d:
        ref = d["positions"].astype(np.float64)
        bone_names = [str(n) for n in d["bone_names"]]
    sk = motion.skeleton
    names = list(sk.names) + list(sk.end_site_names)
    assert sorted(names) == sorted(bone_names)  # 21 joints + 6 end sites, same names
    ref = ref[:, [bone_names.index(n) for n in names]]
    ref[..., 0] *= -1.0  # the source engine is left-handed
    assert ref.shape[0] == motion.num_frames
    pos = forward_kinematics(sk, torch.from_numpy(motion.rotations.copy()),
                             torch.from_numpy(motion.root_translation.copy()), include_end_sites=True)
    err = np.abs(pos.numpy() - ref).max()
    assert err < 1e-6, f"{clip}: max |FK - oracle| = {err:.3g} m"
    np.testing.assert_allclose(motion.positions(include_end_sites=True), pos.numpy(), atol=1e-12)


def _random_skeleton(rng: np.random.Generator, J: int = 12) -> Skeleton:
    parents = [-1] + [int(rng.integers(0, i)) for i in range(1, J)]
    orders = [TAIT_BRYAN_ORDERS[i % 6] for i in range(J)]
    channels = tuple(
        (("Xposition", "Yposition", "Zposition") if j == 0 else ()) + tuple(f"{a}rotation" for a in orders[j])
        for j in range(J)
    )
    return Skeleton(
        tuple(f"j{i}" for i in range(J)), parents, rng.normal(size=(J, 3)) * 0.2, channels,
        end_site_parents=[J - 1, 3], end_site_offsets=rng.normal(size=(2, 3)) * 0.1,
    )


def test_fk_matches_scipy_composition_every_order():
    rng = np.random.default_rng(42)
    sk = _random_skeleton(rng)
    T, J = 7, sk.num_joints
    angles = rng.uniform(-np.pi, np.pi, size=(T, J, 3))
    root = rng.normal(size=(T, 3))
    local = np.empty((T, J, 3, 3))
    for j in range(J):
        local[:, j] = euler_to_matrix(torch.from_numpy(angles[:, j]), sk.euler_order(j)).numpy()
    pos = forward_kinematics(sk, local, root, include_end_sites=True).numpy()
    # reference: compose scipy Rotations joint by joint, one frame at a time
    for t in range(T):
        glob = [None] * J
        ref = np.zeros((J + sk.num_end_sites, 3))
        for j in range(J):
            r = Rotation.from_euler(sk.euler_order(j), angles[t, j])
            p = sk.parents[j]
            if p < 0:
                glob[j], ref[j] = r, root[t]
            else:
                glob[j] = glob[p] * r
                ref[j] = ref[p] + glob[p].apply(np.array(sk.offsets[j]))
        for e, p in enumerate(sk.end_site_parents):
            ref[J + e] = ref[p] + glob[p].apply(np.array(sk.end_site_offsets[e]))
        np.testing.assert_allclose(pos[t], ref, atol=1e-12)


def test_fk_batching_offsets_and_global_rotations():
    rng = np.random.default_rng(3)
    sk = _random_skeleton(rng, J=8)
    R = euler_to_matrix(torch.from_numpy(rng.uniform(-3, 3, size=(2, 3, 8, 3))), "ZXY")
    root = torch.from_numpy(rng.normal(size=(2, 3, 3)))
    pos, G = forward_kinematics(sk, R, root, return_global_rotations=True)
    assert pos.shape == (2, 3, 8, 3) and G.shape == (2, 3, 8, 3, 3)
    flat = forward_kinematics(sk, R.reshape(6, 8, 3, 3), root.reshape(6, 3))
    np.testing.assert_allclose(pos.reshape(6, 8, 3).numpy(), flat.numpy(), atol=1e-14)
    # root translation broadcasts; per-batch offsets equal the skeleton's when tiled
    p1 = forward_kinematics(sk, R, torch.zeros(3, dtype=torch.float64))
    p2 = forward_kinematics(sk, R, torch.zeros(3, dtype=torch.float64),
                            offsets=torch.from_numpy(np.broadcast_to(sk.offsets, (2, 3, 8, 3)).copy()))
    np.testing.assert_allclose(p1.numpy(), p2.numpy(), atol=1e-14)
    # the global rotation of a joint is the product of the local ones along its chain
    j = 7
    chain = []
    while j >= 0:
        chain.append(j)
        j = sk.parents[j]
    ref = torch.eye(3, dtype=torch.float64).expand(2, 3, 3, 3)
    for k in reversed(chain):
        ref = ref @ R[..., k, :, :]
    np.testing.assert_allclose(G[..., 7, :, :].numpy(), ref.numpy(), atol=1e-13)
    # bone lengths are kept in any pose
    d = (pos[..., 1:, :] - pos[..., sk.parents[1:].tolist(), :]).norm(dim=-1)
    np.testing.assert_allclose(d.numpy(), np.broadcast_to(sk.bone_lengths()[1:], d.shape), atol=1e-12)
    with pytest.raises(ValueError, match="local_rotations"):
        forward_kinematics(sk, R[..., :5, :, :], root)
    with pytest.raises(ValueError, match="offsets"):
        forward_kinematics(sk, R, root, offsets=torch.zeros(5, 3))


def test_fk_gradcheck_rotations_translation_offsets():
    rng = np.random.default_rng(5)
    sk = _random_skeleton(rng, J=5)
    R0 = euler_to_matrix(torch.from_numpy(rng.uniform(-2, 2, size=(2, 5, 3))), "ZXY")
    root = torch.from_numpy(rng.normal(size=(2, 3))).requires_grad_()
    off = torch.from_numpy(sk.offsets.copy()).requires_grad_()
    ang = torch.from_numpy(rng.uniform(-2, 2, size=(2, 5, 3))).requires_grad_()

    def f(a, r, o):
        return forward_kinematics(sk, euler_to_matrix(a, "ZXY"), r, offsets=o, include_end_sites=True)

    assert torch.autograd.gradcheck(f, (ang, root, off), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradcheck(lambda R: forward_kinematics(sk, R, root.detach()),
                                    (R0.clone().requires_grad_(),), eps=1e-6, atol=1e-7)


def test_joint_translations_replace_offsets_of_translating_joints():
    sk = rgbd_dog_skeleton()
    T, J = 3, sk.num_joints
    R = torch.eye(3, dtype=torch.float64).expand(T, J, 3, 3)
    root = torch.zeros(T, 3, dtype=torch.float64)
    rest = forward_kinematics(sk, R, root)
    np.testing.assert_allclose(rest[0].numpy(), sk.rest_positions(), atol=1e-14)
    jt = torch.from_numpy(np.broadcast_to(sk.offsets, (T, J, 3)).copy())
    ls, arm, spine = sk.index("lShoulder"), sk.index("lArm"), sk.index("spine01")
    jt[:, ls, 1] += 0.05  # slide the left scapula up 5 cm
    jt[:, spine, 0] += 1.0  # a non-translating joint: ignored
    moved = forward_kinematics(sk, R, root, joint_translations=jt)
    diff = (moved - rest).numpy()
    np.testing.assert_allclose(diff[:, ls], [[0, 0.05, 0]] * T, atol=1e-14)
    np.testing.assert_allclose(diff[:, arm], [[0, 0.05, 0]] * T, atol=1e-14)  # children follow
    assert np.abs(diff[:, sk.index("rShoulder")]).max() == 0.0
    assert np.abs(diff[:, spine]).max() == 0.0


def test_fk_is_cheap_enough_for_large_batches():
    """Behaviour, not a timing: 1024 frames of the 43-joint dog run with one loop and stay finite."""
    sk = rgbd_dog_skeleton()
    R = euler_to_matrix(torch.randn(1024, sk.num_joints, 3, dtype=torch.float64,
                                    generator=torch.Generator().manual_seed(0)), "ZXY").requires_grad_()
    pos = forward_kinematics(sk, R, torch.zeros(1024, 3, dtype=torch.float64))
    pos.square().sum().backward()
    assert pos.shape == (1024, 43, 3) and torch.isfinite(R.grad).all()


# ------------------------------------------------------------------------- Skeleton / Motion validation
def test_skeleton_validation_messages():
    ok = dict(names=("a", "b", "c"), parents=[-1, 0, 1], offsets=np.zeros((3, 3)))
    sk = Skeleton(**ok)
    assert sk.num_joints == 3 and sk.children(0) == (1,) and sk.index("c") == 2
    assert sk.euler_order(1) == "ZXY" and sk.translating.tolist() == [True, False, False]
    with pytest.raises(ValueError, match="duplicate joint name 'a'"):
        Skeleton(**{**ok, "names": ("a", "b", "a")})
    with pytest.raises(ValueError, match=r"joint 2 \('c'\): parent must be in \[0, 2\)"):
        Skeleton(**{**ok, "parents": [-1, 0, 2]})
    with pytest.raises(ValueError, match="must be the root"):
        Skeleton(**{**ok, "parents": [0, 0, 1]})
    with pytest.raises(ValueError, match=r"offsets must have shape \(3, 3\)"):
        Skeleton(**{**ok, "offsets": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="not finite"):
        Skeleton(**{**ok, "offsets": np.array([[0, 0, 0], [np.nan, 0, 0], [0, 0, 0]])})
    with pytest.raises(ValueError, match="unknown channel 'Wrotation'"):
        Skeleton(**ok, channels=((), ("Wrotation",), ()))
    with pytest.raises(ValueError, match="end_site_parents"):
        Skeleton(**ok, end_site_parents=[5], end_site_offsets=[[0, 0, 0]])
    with pytest.raises(KeyError, match="no joint 'z'"):
        sk.index("z")
    with pytest.raises(ValueError):  # frozen arrays
        sk.offsets[0, 0] = 1.0
    assert sk == Skeleton(**ok) and sk != sk.with_offsets(np.ones((3, 3)))
    np.testing.assert_allclose(sk.with_offsets(np.ones((3, 3))).bone_lengths(), [0, np.sqrt(3), np.sqrt(3)])


def test_motion_validation_and_slicing():
    sk = Skeleton(("a", "b"), [-1, 0], [[0, 0, 0], [0, 1, 0]])
    R = np.broadcast_to(np.eye(3), (10, 2, 3, 3))
    m = Motion(sk, R, np.zeros((10, 3)), fps=60, name="x")
    s = m.subsample(4)
    assert s.num_frames == 3 and s.fps == 15.0
    assert m.slice(2, 5).num_frames == 3
    bad = R.copy()
    bad[4, 1] *= 2.0
    with pytest.raises(ValueError, match="joint 'b' at frame 4 is not a rotation matrix"):
        Motion(sk, bad, np.zeros((10, 3)))
    with pytest.raises(ValueError, match=r"root_translation must have shape \(10, 3\)"):
        Motion(sk, R, np.zeros((9, 3)))
    with pytest.raises(ValueError, match="fps"):
        Motion(sk, R, np.zeros((10, 3)), fps=0)
