"""Feature columns: exact inverse on real MANN clips (sitting, lying on the side), gradients, invariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skeleton import Motion, Skeleton, forward_kinematics, read_bvh
from skeleton.dogs import LEAF_NAMES, MANN_PARTS, mann_skeleton, rgbd_dog_parts, rgbd_dog_skeleton
from skeleton.features import REPRESENTATIONS, FeatureLayout, Heading, heading_angle, yaw_matrix
from tests.conftest import require_data

# small clips: D1_003 is a sitting/lying clip (hip x axis straight down), D1_006_KAN01_002 has the dog
# lying on its side (hip z axis vertical), D1_010_KAN01_002 is locomotion.
CLIPS = ("D1_003_KAN01_001", "D1_006_KAN01_002", "D1_010_KAN01_002")


@pytest.fixture(scope="module")
def clips() -> list[Motion]:
    train = require_data("mann-dog", "train")
    return [read_bvh(train / f"{c}.bvh").subsample(3) for c in CLIPS]


@pytest.fixture(scope="module")
def layouts(clips) -> dict[str, FeatureLayout]:
    sk = clips[0].skeleton
    return {r: FeatureLayout.for_skeleton(sk, MANN_PARTS, representation=r, reference=clips) for r in REPRESENTATIONS}


def test_clips_contain_sitting_and_lying_frames(clips):
    R = np.concatenate([m.rotations[:, 0] for m in clips])
    assert (R[:, 1, 0] < -0.95).sum() > 50  # hip x axis pointing down: sitting
    assert (np.abs(R[:, 1, 2]) > 0.95).sum() > 10  # hip z axis vertical: lying on the side


@pytest.mark.parametrize("rep", list(REPRESENTATIONS))
def test_roundtrip_reproduces_joint_positions(clips, layouts, rep):
    layout = layouts[rep]
    for m in clips:
        Y, heading = layout.to_features(m)
        assert Y.shape == (m.num_frames, layout.num_columns) and Y.dtype == np.float64
        R, p = layout.from_features(torch.from_numpy(Y))
        assert torch.allclose(p[:, [0, 2]], torch.zeros(m.num_frames, 2, dtype=p.dtype))
        R, p = layout.restore(R, p, heading)
        P = forward_kinematics(m.skeleton, R, p, include_end_sites=True).numpy()
        err = np.abs(P - m.positions(include_end_sites=True)).max()
        assert err < 1e-6, f"{m.name}: {err} m"


def test_heading_is_continuous_where_the_hip_x_axis_flips(clips):
    for m in clips:
        a = heading_angle(m.rotations[:, 0])
        jump = np.abs(np.angle(np.exp(1j * np.diff(a))))
        assert np.degrees(jump).max() < 45, m.name  # 3 frames at 60 fps
    # the naive rule (heading of the hip's x axis) does flip on these clips: the test above means something
    R = np.concatenate([m.rotations[:, 0] for m in clips])
    naive = np.arctan2(-R[:, 2, 0], R[:, 0, 0])
    assert np.degrees(np.abs(np.angle(np.exp(1j * np.diff(naive))))).max() > 90


def test_heading_angle_torch_matches_numpy_and_is_additive():
    rng = np.random.default_rng(0)
    from skeleton.rotations import axis_angle_to_matrix

    R = axis_angle_to_matrix(torch.from_numpy(rng.normal(size=(50, 3)))).numpy()
    a = heading_angle(R)
    assert np.allclose(heading_angle(torch.from_numpy(R)).numpy(), a)
    shift = rng.uniform(-3, 3, size=50)
    b = heading_angle(yaw_matrix(shift) @ R)
    assert np.allclose(np.angle(np.exp(1j * (b - a - shift))), 0, atol=1e-12)


@pytest.mark.parametrize("rep", list(REPRESENTATIONS))
def test_invariant_to_vertical_rotation_and_horizontal_translation(clips, layouts, rep):
    layout = layouts[rep]
    m = clips[1]
    rng = np.random.default_rng(1)
    alpha, shift = rng.uniform(-np.pi, np.pi), np.array([rng.normal() * 3, 0.0, rng.normal() * 3])
    Ry = yaw_matrix(alpha)
    rots = m.rotations.copy()
    rots[:, 0] = Ry @ rots[:, 0]
    moved = Motion(m.skeleton, rots, m.root_translation @ Ry.T + shift, fps=m.fps, name="moved")
    Y0, h0 = layout.to_features(m)
    Y1, h1 = layout.to_features(moved)
    assert np.abs(Y1 - Y0).max() < 1e-10
    assert np.allclose(np.angle(np.exp(1j * (h1.angle - h0.angle - alpha))), 0, atol=1e-10)
    xz = (m.root_translation @ Ry.T + shift)[:, [0, 2]]
    assert np.allclose(h1.position, xz)
    # and the moved heading restores the moved motion
    R, p = layout.restore(*layout.from_features(Y1), h1)
    assert np.abs(forward_kinematics(m.skeleton, R, p).numpy() - moved.positions()).max() < 1e-6


@pytest.mark.parametrize("rep", list(REPRESENTATIONS))
def test_gradients_through_from_features_and_fk(clips, layouts, rep):
    layout = layouts[rep]
    Y, _ = layout.to_features(clips[2])
    Y = torch.from_numpy(Y[[3, 40]]).clone().requires_grad_(True)

    def f(y):
        R, p = layout.from_features(y)
        return forward_kinematics(layout.skeleton, R, p, include_end_sites=True)

    assert torch.autograd.gradcheck(f, (Y,), eps=1e-6, atol=1e-6, fast_mode=True)


def test_part_columns_contiguous_in_leaf_order(layouts):
    for rep, layout in layouts.items():
        d = REPRESENTATIONS[rep]
        assert list(layout.part_columns) == list(LEAF_NAMES)
        stops = 0
        for part, (a, b) in layout.part_columns.items():
            assert a == stops
            stops = b
            n = len(MANN_PARTS[part]) * d + (1 if part == "spine" else 0)
            assert b - a == n, part
        assert stops == layout.num_columns == 1 + 21 * d
        a, b = layout.part_columns["spine"]
        assert a <= layout.height_column < b
        for name, (s, e) in layout.joint_columns.items():
            part = next(p for p, js in MANN_PARTS.items() if name in js)
            pa, pb = layout.part_columns[part]
            assert pa <= s < e <= pb
        assert len(layout.column_names) == layout.num_columns and "" not in layout.column_names


def test_from_features_batched_shapes(layouts):
    layout = layouts["sixd"]
    Y = torch.randn(2, 5, layout.num_columns, dtype=torch.float64)
    R, p = layout.from_features(Y)
    assert R.shape == (2, 5, 21, 3, 3) and p.shape == (2, 5, 3)
    eye = torch.eye(3, dtype=R.dtype)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=1e-10)
    assert torch.allclose(p[..., 1], Y[..., layout.height_column])


def test_excluded_and_childless_joints_get_their_reference_rotation(clips):
    m = clips[2]
    sk = m.skeleton
    ref = np.array(FeatureLayout.for_skeleton(sk, MANN_PARTS, reference=m).reference_rotations)
    lay = FeatureLayout.for_skeleton(sk, MANN_PARTS, reference=ref, exclude=("Tail1",))
    full = FeatureLayout.for_skeleton(sk, MANN_PARTS)
    assert lay.num_columns == full.num_columns - 6 and "Tail1" not in lay.joint_columns
    R, _ = lay.from_features(lay.to_features(m)[0])
    assert np.allclose(R[:, sk.index("Tail1")].numpy(), ref[sk.index("Tail1")])
    # RGBD-Dog: childless joints (nose, fingers, toes, tail end, ear tips) and ears out of the parts
    rg = rgbd_dog_skeleton()
    lay = FeatureLayout.for_skeleton(rg, rgbd_dog_parts(include_ears=False))
    for name in ("nose", "lFinger", "rToe", "tailEnd", "lEarInner", "rEarOuter"):
        assert name not in lay.joint_columns
    assert "lHand" in lay.joint_columns and "head" in lay.joint_columns
    Y = torch.zeros(3, lay.num_columns, dtype=torch.float64)
    R, _ = lay.from_features(Y + lay.encode(torch.eye(3).expand(3, 43, 3, 3).double(), torch.zeros(3, 3))[0])
    assert torch.allclose(R, torch.eye(3, dtype=R.dtype).expand_as(R))


def test_joint_translations_are_refused_unless_ignored():
    rg = rgbd_dog_skeleton()
    T = 4
    jt = np.broadcast_to(rg.offsets, (T, 43, 3)).copy()
    m = Motion(rg, np.broadcast_to(np.eye(3), (T, 43, 3, 3)), np.zeros((T, 3)), jt)
    FeatureLayout.for_skeleton(rg, rgbd_dog_parts()).to_features(m)  # equal to the offsets: fine
    jt[:, rg.index("lShoulder"), 1] += 0.02
    m = Motion(rg, m.rotations, m.root_translation, jt)
    with pytest.raises(ValueError, match="lShoulder"):
        FeatureLayout.for_skeleton(rg, rgbd_dog_parts()).to_features(m)
    FeatureLayout.for_skeleton(rg, rgbd_dog_parts(), ignore_joint_translations=True).to_features(m)


def test_bad_input_is_refused(layouts):
    sk = mann_skeleton()
    layout = layouts["sixd"]
    with pytest.raises(ValueError, match="features must have shape"):
        layout.from_features(torch.zeros(3, layout.num_columns + 1))
    with pytest.raises(ValueError, match="two parts"):
        FeatureLayout.for_skeleton(sk, {**MANN_PARTS, "head": ("Neck", "Head", "Tail1")})
    with pytest.raises(ValueError, match="leaves"):
        FeatureLayout.for_skeleton(sk, {k: v for k, v in MANN_PARTS.items() if k != "tail"})
    with pytest.raises(ValueError, match="representation"):
        FeatureLayout.for_skeleton(sk, MANN_PARTS, representation="euler_deg")
    with pytest.raises(KeyError):
        FeatureLayout.for_skeleton(sk, {**MANN_PARTS, "tail": ("Tail", "Tail2")})
    other = Skeleton(("a", "b"), [-1, 0], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="skeleton differs"):
        layout.to_features(Motion(other, np.broadcast_to(np.eye(3), (2, 2, 3, 3)), np.zeros((2, 3))))
    with pytest.raises(ValueError, match="does not match"):
        layout.restore(torch.eye(3).expand(4, 21, 3, 3), torch.zeros(4, 3), Heading(np.zeros(3), np.zeros((3, 2))))
