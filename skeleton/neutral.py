"""The neutral pose of a dog skeleton: the local rotations of a dog standing, on which the gaits are built.

For the MANN skeleton, the chordal mean local rotation of every joint over the upright frames of five MANN
training clips of locomotion (:data:`NEUTRAL_CLIPS`), with each joint's flexion axis and range
(:func:`fit_neutral_pose`), shipped as ``skeleton/data/mann_neutral_pose.json``. Other skeletons use their
rest pose if it stands and otherwise a pose built from the part partition (:func:`neutral_pose`). The
leg chains and part checks here are shared with :mod:`skeleton.gaits`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources

import numpy as np
import torch

from .dogs import LEGS
from .kinematics import forward_kinematics
from .rotations import rotation_between
from .skeleton import Motion, Skeleton

__all__ = ["NeutralPose", "neutral_pose", "fit_neutral_pose", "NEUTRAL_CLIPS", "MANN_ATTRIBUTION"]

#: MANN training clips whose upright frames give the built-in MANN neutral pose.
NEUTRAL_CLIPS = (
    "D1_007_KAN01_001",
    "D1_009_KAN01_001",
    "D1_010_KAN01_003",
    "D1_ex01_KAN01_001",
    "D1_ex04_KAN02_003",
)

MANN_ATTRIBUTION = (
    "Neutral pose fitted from the MANN dog motion capture (Zhang, Starke, Komura, Saito, 'Mode-Adaptive "
    "Neural Networks for Quadruped Motion Control', SIGGRAPH 2018), CC BY-NC 4.0."
)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking direction ``a`` to direction ``b``."""
    return rotation_between(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)).numpy()


def _fk(skeleton: Skeleton, rotations: np.ndarray, root: np.ndarray, sites: bool = True):
    with torch.no_grad():
        P, G = forward_kinematics(
            skeleton, torch.from_numpy(np.ascontiguousarray(rotations)),
            torch.from_numpy(np.ascontiguousarray(root)), include_end_sites=sites, return_global_rotations=True,
        )
    return P.numpy(), G.numpy()


def _default_parts(skeleton: Skeleton) -> dict[str, tuple[str, ...]]:
    from . import dogs

    if skeleton.names == dogs.MANN_JOINTS:
        return dict(dogs.MANN_PARTS)
    if skeleton.names == dogs.RGBD_DOG_JOINTS:
        return dict(dogs.RGBD_DOG_PARTS)
    raise ValueError("parts are needed for a skeleton other than MANN's or RGBD-Dog's")


def _check_parts(skeleton: Skeleton, parts: Mapping[str, Sequence[str]]) -> dict[str, tuple[int, ...]]:
    need = set(LEGS) | {"spine", "head", "tail"}
    if not need <= set(parts):
        raise ValueError(f"parts must include {sorted(need)}, got {sorted(parts)}")
    out = {}
    for p in need:
        idx = tuple(sorted(skeleton.index(n) for n in parts[p]))
        if not idx:
            raise ValueError(f"part {p!r} has no joints")
        out[p] = idx
    if 0 not in out["spine"]:
        raise ValueError(f"the root {skeleton.names[0]!r} must be in the 'spine' part")
    return out


@dataclass(frozen=True)
class _Chain:
    joints: tuple[int, ...]  # flexing joints, proximal to distal
    points: tuple[int, ...]  # FK point indices (joints, then end sites at J + e): joint 0's, ..., the tip
    parent: int  # parent of the first joint


def _leg_chain(skeleton: Skeleton, joints: tuple[int, ...], part: str) -> _Chain:
    """The leg's chain: its joints in order (each the previous one's child) and its tip."""
    js = list(joints)
    for a, b in zip(js[:-1], js[1:], strict=True):
        if skeleton.parents[b] != a:
            raise ValueError(f"leg part {part!r} must be a chain (parent of {skeleton.names[b]!r} is not "
                             f"{skeleton.names[a]!r})")
    last = js[-1]
    sites = np.flatnonzero(skeleton.end_site_parents == last)
    points = list(js)
    if sites.size:
        points.append(skeleton.num_joints + int(sites[0]))
        flex = tuple(js)
    else:
        if len(js) < 2:
            raise ValueError(f"leg part {part!r} needs two joints or an end site")
        flex = tuple(js[:-1])
    return _Chain(flex, tuple(points), int(skeleton.parents[js[0]]))



# ---------------------------------------------------------------------------------------------- neutral
@dataclass(frozen=True, eq=False)
class NeutralPose:
    """A neutral (standing) pose and, optionally, each joint's observed flexion axis and range.

    Parameters
    ----------
    rotations
        ``(J, 3, 3)`` local rotations, the root's relative to the heading.
    flexion_axes
        ``(J, 3)`` unit axes in each joint's own frame (``R = N @ Rot(axis, angle)``): the principal axis of
        the joint's rotations away from the neutral pose in data; ``None``: the body's lateral axis.
    flexion_ranges
        ``(J, 2)`` radians: the 0.5th and 99.5th percentiles of the angle about that axis in data; ``None``:
        the generic limits of the leg IK.
    """

    rotations: np.ndarray
    flexion_axes: np.ndarray | None = None
    flexion_ranges: np.ndarray | None = None

    def __post_init__(self) -> None:
        R = np.array(self.rotations, dtype=np.float64)
        if R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ValueError(f"neutral rotations must have shape (J, 3, 3), got {R.shape}")
        err = np.abs(np.einsum("jki,jkl->jil", R, R) - np.eye(3)).max() if len(R) else 0.0
        if err > 1e-6 or np.any(np.linalg.det(R) < 0):
            raise ValueError("neutral rotations must be rotation matrices")
        object.__setattr__(self, "rotations", R)
        J = R.shape[0]
        if (self.flexion_axes is None) != (self.flexion_ranges is None):
            raise ValueError("flexion_axes and flexion_ranges go together")
        if self.flexion_axes is not None:
            ax = np.array(self.flexion_axes, dtype=np.float64)
            rg = np.array(self.flexion_ranges, dtype=np.float64)
            if ax.shape != (J, 3) or rg.shape != (J, 2):
                raise ValueError(f"flexion_axes must be ({J}, 3) and flexion_ranges ({J}, 2)")
            object.__setattr__(self, "flexion_axes", ax / np.linalg.norm(ax, axis=1, keepdims=True))
            object.__setattr__(self, "flexion_ranges", rg)


def fit_neutral_pose(
    motions: Sequence[Motion], min_height: float = 0.38, max_tilt_deg: float = 25.0
) -> NeutralPose:
    """Neutral pose of upright frames: each joint's chordal mean local rotation, flexion axis and range.

    Upright: root higher than ``min_height`` metres and its local y axis within ``max_tilt_deg`` of
    vertical. The root's rotation is taken relative to the heading (:func:`skeleton.features.heading_angle`).
    A joint's flexion axis is the principal axis (second moment) of the rotation vectors of
    ``N^T R`` over those frames; its range, the 0.5th and 99.5th percentiles of their projections on it.
    """
    from .features import heading_angle, mean_rotations, yaw_matrix
    from .rotations import matrix_to_axis_angle

    rots = []
    for m in motions:
        R = np.array(m.rotations)
        up = (m.root_translation[:, 1] > min_height) & (R[:, 0, 1, 1] > math.cos(math.radians(max_tilt_deg)))
        R = R[up]
        R[:, 0] = yaw_matrix(-heading_angle(R[:, 0])) @ R[:, 0]
        rots.append(R)
    R = np.concatenate(rots)
    if len(R) == 0:
        raise ValueError("no upright frames in the motions")
    N = mean_rotations(R)
    v = matrix_to_axis_angle(torch.from_numpy(np.einsum("jki,tjkl->tjil", N, R))).numpy()  # (T, J, 3)
    M = np.einsum("tja,tjb->jab", v, v)
    _, vecs = np.linalg.eigh(M)
    axes = vecs[..., -1]  # (J, 3) principal axes
    axes *= np.where(axes[np.arange(len(axes)), np.argmax(np.abs(axes), axis=1)] < 0, -1.0, 1.0)[:, None]
    proj = np.einsum("tja,ja->tj", v, axes)
    ranges = np.stack([np.percentile(proj, 0.5, axis=0), np.percentile(proj, 99.5, axis=0)], axis=1)
    return NeutralPose(N, axes, ranges)


def _builtin_mann_neutral() -> NeutralPose:
    from .rotations import quaternion_to_matrix

    data = json.loads(resources.files("skeleton").joinpath("data", "mann_neutral_pose.json").read_text())
    names = data["joints"]
    q = np.array([data["quaternions_wxyz"][n] for n in names])
    return NeutralPose(
        quaternion_to_matrix(torch.from_numpy(q)).numpy(),
        np.array([data["flexion_axes"][n] for n in names]),
        np.array([data["flexion_ranges_rad"][n] for n in names]),
    )


def _standing_rest(skeleton: Skeleton, parts: dict[str, tuple[int, ...]]) -> bool:
    P = skeleton.rest_positions(include_end_sites=True)
    for leg in LEGS:
        ch = _leg_chain(skeleton, parts[leg], leg)
        length = sum(np.linalg.norm(P[b] - P[a]) for a, b in zip(ch.points[:-1], ch.points[1:], strict=True))
        if P[ch.points[0], 1] - P[ch.points[-1], 1] < 0.5 * length:
            return False
    return True


#: Sagittal angles (degrees from straight down, positive forward) of a leg's bones, proximal to distal,
#: for the constructed neutral pose; further bones take the last value.
FRONT_LEG_ANGLES = (35.0, -35.0, 0.0, 20.0, 60.0)
HIND_LEG_ANGLES = (30.0, -40.0, 5.0, 60.0)


def _constructed_neutral(skeleton: Skeleton, parts: dict[str, tuple[int, ...]]) -> np.ndarray:
    """A standing pose from the part partition, for skeletons whose rest pose does not stand.

    The rest pose's body axes (forward: root to the head's first joint; left: from the right legs' first
    joints to the left ones') are turned onto the world's (x forward, y up, z left); spine joints keep
    their rest rotation; the neck rises 45 degrees, the skull points 20 degrees below the horizontal; the
    tail points back and 30 degrees down; the leg bones follow :data:`FRONT_LEG_ANGLES` /
    :data:`HIND_LEG_ANGLES`. Each joint turns its first child bone (in its part) by the smallest rotation.
    """
    J = skeleton.num_joints
    P = skeleton.rest_positions(include_end_sites=True)
    fwd = P[parts["head"][0]] - P[0]
    left = np.mean([P[parts[p][0]] for p in ("back_left_leg", "front_left_leg")], 0) - np.mean(
        [P[parts[p][0]] for p in ("back_right_leg", "front_right_leg")], 0
    )
    f = fwd / np.linalg.norm(fwd)
    up = np.cross(left, f)
    up /= np.linalg.norm(up)
    z = np.cross(f, up)
    B = np.stack([f, up, z], axis=1)  # rest body axes as columns
    R = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    R[0] = B.T
    part_of = {j: p for p, js in parts.items() for j in js}

    def direction(deg_fwd: float, down: bool = True) -> np.ndarray:
        a = math.radians(deg_fwd)
        return np.array([math.sin(a), -math.cos(a) if down else math.cos(a), 0.0])

    targets: dict[int, np.ndarray] = {}
    for leg in LEGS:
        ch = _leg_chain(skeleton, parts[leg], leg)
        table = FRONT_LEG_ANGLES if leg.startswith("front") else HIND_LEG_ANGLES
        for k, j in enumerate(ch.joints):
            targets[j] = direction(table[min(k, len(table) - 1)])
    head = [j for j in parts["head"]]
    for k, j in enumerate(head):
        last = k == len(head) - 1 or not any(skeleton.parents[c] == j for c in head)
        targets[j] = np.array([math.cos(math.radians(-20)), math.sin(math.radians(-20)), 0.0]) if last else (
            np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
        )
    for j in parts["tail"]:
        targets[j] = np.array([-math.cos(math.radians(30)), -math.sin(math.radians(30)), 0.0])
    G = np.zeros((J, 3, 3))
    G[0] = R[0]
    for j in range(1, J):
        p = skeleton.parents[j]
        if j in targets:
            kids = [c for c in range(J) if skeleton.parents[c] == j and part_of.get(c) == part_of.get(j)]
            if not kids:
                kids = [c for c in range(J) if skeleton.parents[c] == j]
            if kids:
                off = skeleton.offsets[kids[0]]
            else:
                sites = np.flatnonzero(skeleton.end_site_parents == j)
                off = skeleton.end_site_offsets[sites[0]] if sites.size else np.zeros(3)
            if np.linalg.norm(off) > 1e-9:
                R[j] = _min_rotation(off, G[p].T @ targets[j])
        G[j] = G[p] @ R[j]
    return R


def neutral_pose(skeleton: Skeleton, parts: Mapping[str, Sequence[str]] | None = None) -> NeutralPose:
    """The neutral (standing) pose of a skeleton (see the module docstring).

    MANN: the shipped pose fitted from MANN data (with flexion axes and ranges); a skeleton whose rest
    pose stands: its rest pose (identity rotations); otherwise a pose constructed from the part partition.
    """
    from . import dogs

    if skeleton.names == dogs.MANN_JOINTS and np.array_equal(skeleton.parents, dogs.mann_skeleton().parents):
        return _builtin_mann_neutral()
    idx = _check_parts(skeleton, parts if parts is not None else _default_parts(skeleton))
    if _standing_rest(skeleton, idx):
        return NeutralPose(np.broadcast_to(np.eye(3), (skeleton.num_joints, 3, 3)))
    return NeutralPose(_constructed_neutral(skeleton, idx))
