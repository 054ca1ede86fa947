"""The dog skeletons: the paper's 43-joint definition, MANN built in vs a real MANN file, parts, W1."""

from __future__ import annotations

import numpy as np
import pytest

from skeleton import dogs, read_bvh
from tests.conftest import require_data

# The paper's W1 vector, as printed in the method text (docs/rgbd-dog-method-excerpt.txt).
PAPER_W1 = [5, 5, 5, 0.8, 0.5, 0.8, 1, 1, 1, 0.8, 0.5, 0.8, 1, 1, 1, 0.8, 0.5, 0.5, 0.8, 1, 1, 0.1, 0, 0.1, 0,
            0.8, 1, 1, 1, 1, 0.8, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
PAPER_PARENTS = [-1, 0, 1, 2, 3, 4, 5, 6, 7, 2, 9, 10, 11, 12, 13, 2, 15, 16, 17, 18, 19, 19, 21, 19, 23, 0, 25,
                 26, 27, 28, 0, 30, 31, 32, 33, 0, 35, 36, 37, 38, 39, 40, 41]


def _covers_once(parts, names):
    flat = [n for leaf in parts.values() for n in leaf]
    return sorted(flat) == sorted(names) and len(flat) == len(set(flat))


def test_rgbd_dog_definition():
    sk = dogs.rgbd_dog_skeleton()
    assert sk.num_joints == 43 and sk.parents.tolist() == PAPER_PARENTS
    assert sk.names[:3] == ("root", "spine01", "spine02") and sk.names[20] == "nose" and sk.names[42] == "tailEnd"
    assert [sk.names[i] for i in (3, 9, 15, 21, 25, 30, 35)] == [
        "lShoulder", "rShoulder", "neck01", "lEarInner", "lLeg", "rLeg", "tailBase"]
    np.testing.assert_array_equal(dogs.rgbd_dog_w1(), PAPER_W1)
    assert [sk.names[i] for i in np.flatnonzero(sk.translating)] == [
        "root", "lShoulder", "rShoulder", "lEarInner", "rEarInner"]
    assert all(sk.euler_order(j) == "ZXY" for j in range(43))
    parts = dogs.RGBD_DOG_PARTS
    assert tuple(parts) == dogs.LEAF_NAMES == (
        "tail", "back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg", "spine", "head")
    assert _covers_once(parts, sk.names)
    # table of docs/skeletons.md, by index range
    want = {"spine": range(0, 3), "front_left_leg": range(3, 9), "front_right_leg": range(9, 15),
            "head": range(15, 25), "back_left_leg": range(25, 30), "back_right_leg": range(30, 35),
            "tail": range(35, 43)}
    for leaf, idx in want.items():
        assert parts[leaf] == tuple(sk.names[i] for i in idx), leaf
    no_ears = dogs.rgbd_dog_parts(include_ears=False)
    assert _covers_once(no_ears, [n for n in sk.names if n not in dogs.RGBD_DOG_EARS])
    # W1 of the ears: 0.1 at the bases, 0 at the tips
    w = dict(zip(sk.names, dogs.rgbd_dog_w1(), strict=True))
    assert [w[n] for n in dogs.RGBD_DOG_EARS] == [0.1, 0.0, 0.1, 0.0]


def test_rgbd_dog_rest_pose_is_a_standing_dog():
    sk = dogs.rgbd_dog_skeleton()
    P = sk.rest_positions()
    feet = P[sk.indices(["lFinger", "rFinger", "lToe", "rToe"])]
    assert np.ptp(feet[:, 1]) < 1e-12  # all four paws on one ground plane
    height = P[sk.index("spine02"), 1] - feet[0, 1]
    assert 0.4 < height < 0.7  # a medium dog at the withers
    assert P[sk.index("nose"), 0] > P[sk.index("spine02"), 0] > 0 > P[sk.index("tailEnd"), 0]  # facing +x
    # left/right mirror images in z
    for n in sk.names:
        if n[0] == "l" and n[1].isupper():
            a, b = P[sk.index(n)], P[sk.index("r" + n[1:])]
            np.testing.assert_allclose(a * [1, 1, -1], b, atol=1e-15)
            assert a[2] > 0
    assert (sk.bone_lengths()[1:] > 0).all()


def test_mann_skeleton_equals_a_real_mann_file():
    path = sorted(require_data("mann-dog", "train").glob("*.bvh"))[0]
    read = read_bvh(path, unit="cm").skeleton
    built = dogs.mann_skeleton()
    assert built.same_topology(read)
    # equal exactly, apart from the root OFFSET, which varies per clip and is not used
    offsets = read.offsets.copy()
    offsets[0] = 0.0
    assert built == read.with_offsets(offsets)
    assert built.names == dogs.MANN_JOINTS and built.end_site_names == (
        "HeadSite", "LeftHandSite", "RightHandSite", "LeftFootSite", "RightFootSite", "Tail1Site")


def test_mann_parts_and_w1():
    sk = dogs.mann_skeleton()
    parts = dogs.MANN_PARTS
    assert tuple(parts) == dogs.LEAF_NAMES and _covers_once(parts, sk.names)
    assert parts["spine"] == ("Hips", "Spine", "Spine1") and parts["head"] == ("Neck", "Head")
    w = dict(zip(sk.names, dogs.mann_w1(), strict=True))
    assert w["Hips"] == w["Spine"] == w["Spine1"] == 5
    assert w["LeftShoulder"] == w["RightUpLeg"] == 0.8  # bases of limbs
    assert w["LeftArm"] == w["RightArm"] == 0.5  # middle of a front limb
    assert w["LeftHand"] == w["RightFoot"] == w["Tail"] == w["Tail1"] == 1
    assert w["Neck"] == 0.8 and w["Head"] == 1
    assert dogs.mann_w1(include_end_sites=True).shape == (27,)
    # the W1 of corresponding joints agree
    rw = dict(zip(dogs.RGBD_DOG_JOINTS, dogs.rgbd_dog_w1(), strict=True))
    for mn, rn in dogs.MANN_TO_RGBD_DOG.items():
        if mn in w:
            assert w[mn] == rw[rn], (mn, rn)


def test_mann_to_rgbd_dog_correspondence():
    mann, rgbd = dogs.mann_skeleton(), dogs.rgbd_dog_skeleton()
    m_names = set(mann.names) | set(mann.end_site_names)
    assert set(dogs.MANN_TO_RGBD_DOG) <= m_names and set(dogs.MANN_TO_RGBD_DOG.values()) <= set(rgbd.names)
    assert len(set(dogs.MANN_TO_RGBD_DOG.values())) == len(dogs.MANN_TO_RGBD_DOG)  # one to one
    m_part = dogs.part_of_joint(dogs.MANN_PARTS)
    r_part = dogs.part_of_joint(dogs.RGBD_DOG_PARTS)
    for mn, rn in dogs.MANN_TO_RGBD_DOG.items():
        if mn in m_part:
            assert m_part[mn] == r_part[rn], (mn, rn)  # same body part
    with pytest.raises(ValueError, match="in two parts"):
        dogs.part_of_joint({"a": ("x",), "b": ("x",)})
