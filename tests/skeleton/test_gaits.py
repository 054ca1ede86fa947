"""Procedural gaits: joint rotations within the MANN data's ranges, feet on the ground, seeded, any skeleton."""

from __future__ import annotations

import json
import sys
from importlib import resources

import numpy as np
import pytest
import torch

from skeleton import Skeleton, read_bvh
from skeleton.dogs import MANN_PARTS, mann_skeleton, rgbd_dog_parts, rgbd_dog_skeleton
from skeleton.features import FeatureLayout, heading_angle, yaw_matrix
from skeleton.gaits import GAITS, LEG_PARTS, NEUTRAL_CLIPS, generate, neutral_pose
from skeleton.rotations import matrix_to_axis_angle
from tests.conftest import ROOT, require_data

# upright locomotion of the MANN training clips (the neutral pose's clips and three faster ones)
RANGE_CLIPS = NEUTRAL_CLIPS + ("D1_009_KAN01_002", "D1_010_KAN01_002", "D1_010_KAN01_004")
MARGIN = np.radians(5.0)


@pytest.fixture(scope="module")
def mann_clips():
    train = require_data("mann-dog", "train")
    return {c: read_bvh(train / f"{c}.bvh") for c in RANGE_CLIPS}


def relative_rotvecs(R, N):
    """Rotation vectors (T, J, 3) of N^T R, the root's relative to the heading."""
    R = np.array(R)
    R[:, 0] = yaw_matrix(-heading_angle(R[:, 0])) @ R[:, 0]
    return matrix_to_axis_angle(torch.from_numpy(np.einsum("jki,tjkl->tjil", N, R))).numpy()


@pytest.fixture(scope="module")
def mann_ranges(mann_clips):
    N = neutral_pose(mann_skeleton()).rotations
    vs = []
    for m in mann_clips.values():
        up = (m.root_translation[:, 1] > 0.38) & (m.rotations[:, 0, 1, 1] > np.cos(np.radians(25)))
        vs.append(relative_rotvecs(m.rotations[up], N))
    V = np.concatenate(vs)
    return N, V.min(0), V.max(0)


CASES = [
    ("walk", None, 0.0),
    ("walk", 0.5, 0.8),
    ("trot", None, 0.0),
    ("trot", 2.6, -0.6),
    ("canter", None, 0.0),
    ("canter", 4.0, 0.5),
]


@pytest.mark.parametrize("gait,speed,turn", CASES)
def test_mann_gait_rotations_within_the_data_ranges(mann_ranges, gait, speed, turn):
    N, lo, hi = mann_ranges
    m = generate(mann_skeleton(), gait, speed=speed, turn_rate=turn, duration=2.0, fps=30, seed=3)
    v = relative_rotvecs(m.rotations, N)
    over = np.maximum(v - hi - MARGIN, lo - MARGIN - v).max(0)  # (J, 3), > 0 outside
    j, a = np.unravel_index(np.argmax(over), over.shape)
    assert over.max() <= 0, f"{mann_skeleton().names[j]} axis {a}: {np.degrees(over[j, a]):.1f} deg outside"


def tips_and_others(sk, parts):
    from skeleton.gaits import _check_parts, _leg_chain

    idx = _check_parts(sk, parts)
    tips = [_leg_chain(sk, idx[leg], leg).points[-1] for leg in LEG_PARTS]
    others = [k for k in range(sk.num_joints + sk.num_end_sites) if k not in tips]
    return tips, others


def renamed_mann():
    """MANN's topology under other names: its rest pose (limbs along +x) does not stand."""
    sk = mann_skeleton()
    names = tuple(f"j_{n}" for n in sk.names)
    parts = {k: tuple(f"j_{n}" for n in v) for k, v in MANN_PARTS.items()}
    return Skeleton(names, sk.parents, sk.offsets, sk.channels, sk.end_site_parents, sk.end_site_offsets), parts


SKELETONS = {
    "mann": (mann_skeleton, lambda: MANN_PARTS),
    "rgbd_dog": (rgbd_dog_skeleton, lambda: rgbd_dog_parts()),
    "constructed": (lambda: renamed_mann()[0], lambda: renamed_mann()[1]),
}


@pytest.mark.parametrize("which", list(SKELETONS))
@pytest.mark.parametrize("gait", list(GAITS))
def test_feet_touch_the_ground_periodically_and_the_body_stays_above(which, gait):
    sk, parts = SKELETONS[which][0](), SKELETONS[which][1]()
    fps = 60.0
    m = generate(sk, gait, parts=parts, duration=3.0, fps=fps, seed=1)
    P = m.positions(include_end_sites=True)
    tips, others = tips_and_others(sk, parts)
    assert P[:, others, 1].min() > -0.01, "a joint goes below the ground"
    assert P[:, tips, 1].min() > -0.03, "a paw sinks into the ground"
    assert m.root_translation[:, 1].min() > 0.25
    # every paw comes down to the ground and lifts off again in every stride window
    stride = int(np.ceil(fps / 1.3))  # longer than any stride period used here
    for k, tip in enumerate(tips):
        y = P[:, tip, 1]
        for s in range(0, len(y) - stride, stride):
            w = y[s : s + stride]
            assert w.min() < 0.02, f"{LEG_PARTS[k]} does not reach the ground in frames {s}-{s + stride}"
            assert w.max() > 0.02, f"{LEG_PARTS[k]} does not lift in frames {s}-{s + stride}"


@pytest.mark.parametrize("which", ["mann", "rgbd_dog"])
def test_root_moves_forward_along_the_dogs_facing_at_the_given_speed(which):
    sk, parts = SKELETONS[which][0](), SKELETONS[which][1]()
    m = generate(sk, "trot", speed=1.5, duration=2.0, heading=0.7, seed=2, parts=parts)
    xz = m.root_translation[:, [0, 2]]
    dist = np.linalg.norm(xz[-1] - xz[0])
    assert abs(dist / (m.num_frames - 1) * m.fps - 1.5) < 0.02
    # the dog faces where it goes: hips -> head direction along the motion
    P = m.positions()
    head = sk.index(parts["head"][0])
    face = (P[:, head] - P[:, 0])[:, [0, 2]]
    face /= np.linalg.norm(face, axis=1, keepdims=True)
    go = (xz[-1] - xz[0]) / dist
    assert (face @ go).min() > 0.95
    assert np.allclose(go, [np.cos(0.7), -np.sin(0.7)], atol=1e-9)
    # turning: the facing direction turns by turn_rate * duration
    m = generate(sk, "walk", turn_rate=0.5, duration=2.0, seed=2, parts=parts)
    P = m.positions()
    f0, f1 = (P[[0, -1], head] - P[[0, -1], 0])[:, [0, 2]]
    turn = np.arctan2(-f1[1], f1[0]) - np.arctan2(-f0[1], f0[0])
    assert abs(np.angle(np.exp(1j * (turn - 0.5 * (m.num_frames - 1) / m.fps)))) < np.radians(6)


def test_seeded_and_usable_as_features():
    sk = mann_skeleton()
    a = generate(sk, "trot", duration=1.0, seed=5)
    b = generate(sk, "trot", duration=1.0, seed=5)
    c = generate(sk, "trot", duration=1.0, seed=6)
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.root_translation, b.root_translation)
    assert not np.allclose(a.rotations, c.rotations)
    assert generate(sk, "trot", duration=1.0, seed=5, variation=0.0).num_frames == 60
    assert a.fps == 60.0 and a.num_frames == 60
    layout = FeatureLayout.for_skeleton(sk, MANN_PARTS)
    Y, h = layout.to_features(a)
    R, p = layout.restore(*layout.from_features(Y), h)
    assert np.abs(R.numpy() - a.rotations).max() < 1e-9 and np.abs(p.numpy() - a.root_translation).max() < 1e-12


def test_bad_input_is_refused():
    sk = mann_skeleton()
    with pytest.raises(ValueError, match="unknown gait"):
        generate(sk, "gallop")
    with pytest.raises(ValueError, match="speed"):
        generate(sk, "walk", speed=-1)
    with pytest.raises(ValueError, match="duration"):
        generate(sk, "walk", duration=0)
    with pytest.raises(ValueError, match="unknown gait parameters"):
        generate(sk, "walk", stride=3)
    with pytest.raises(ValueError, match="parts"):
        generate(renamed_mann()[0], "walk")
    with pytest.raises(ValueError, match="duty_factor"):
        generate(sk, "walk", duty_factor=1.2)


def test_shipped_neutral_pose_regenerates_from_the_clips():
    data = require_data("mann-dog", "train").parents[1]
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import make_skeleton_data
    finally:
        sys.path.remove(str(ROOT / "bench"))
    fresh = make_skeleton_data.neutral_pose_file(data)
    shipped = json.loads(resources.files("skeleton").joinpath("data", "mann_neutral_pose.json").read_text())
    assert shipped["clips"] == fresh["clips"] == list(NEUTRAL_CLIPS) and "CC BY-NC 4.0" in shipped["licence"]
    assert shipped["joints"] == list(mann_skeleton().names)
    for key in ("quaternions_wxyz", "flexion_axes", "flexion_ranges_rad"):
        for n in shipped["joints"]:
            assert np.allclose(shipped[key][n], fresh[key][n], rtol=0, atol=1e-9), (key, n)


def test_a_route_is_the_same_as_its_keywords():
    from skeleton.gaits import Route

    sk = mann_skeleton()
    kw = dict(speed=1.3, turn_rate=0.4, heading=0.7, start=(1.0, -2.0))
    a = generate(sk, "walk", duration=0.5, fps=30, seed=4, **kw)
    b = generate(sk, "walk", duration=0.5, fps=30, seed=4, route=Route(**kw))
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.root_translation, b.root_translation)
    assert a.name == b.name == "walk 1.3 m/s"
    with pytest.raises(ValueError, match="not both"):
        generate(sk, "walk", route=Route(speed=1.0), turn_rate=0.2)
