"""The dog skeletons: MANN's 21-joint capture skeleton and RGBD-Dog's 43-joint skeleton.

Both come with their partition into the seven leaves of the dog H-GPLVM tree (RGBD-Dog's Figure 14, in
this leaf order): ``tail``, ``back_left_leg``, ``front_left_leg``, ``back_right_leg``, ``front_right_leg``,
``spine``, ``head``; and with the per-joint fitting weights ``W1``.

MANN (Zhang et al., SIGGRAPH 2018)
    The skeleton of the MANN dog capture, built in: names, parents, channel layout (root 6 channels,
    others ``Zrotation Xrotation Yrotation``) and the rest offsets of the BVH files, in metres. The offsets
    are the skeleton's dimensions (the numbers printed in every MANN BVH ``OFFSET``, in centimetres, times
    0.01), not motion data. The files' root ``OFFSET`` differs between clips and is not used (the root's
    position channels are its position), so the built-in root offset is zero. Its rest pose has the
    limbs pointing along +x; Y is up and the dog faces +x.

RGBD-Dog (Kearney et al., CVPR 2020)
    The 43-joint definition re-stated in ``docs/skeletons.md``: names, parents, parts and ``W1`` in index
    order (the paper's vector). Besides the root, ``lShoulder``, ``rShoulder``, ``lEarInner`` and
    ``rEarInner`` carry position channels. The rest offsets are this project's own numbers for a plausible
    medium dog (about 0.55 m at the withers, 0.3 m from the pelvis to the withers, 0.35 m of tail), standing
    with legs straight down, Y up, facing +x like MANN, so that it can be posed and rendered; the real
    dogs' dimensions come from the paper's dataset, which is not available here.

Ears (RGBD-Dog)
    The paper's model does not include the ears (W1 0.1 at their bases, 0 at their tips, so that they only
    slightly steer the head's rotation). :data:`RGBD_DOG_PARTS` puts the four ear joints in the ``head``
    leaf so that the partition covers every joint exactly once; a feature layout that leaves the ears out
    of the model uses :func:`rgbd_dog_parts` with ``include_ears=False`` (the ears then keep their rest
    rotation and translation).
"""

from __future__ import annotations

import numpy as np

from .skeleton import Skeleton

__all__ = [
    "LEGS",
    "LEAF_NAMES",
    "MANN_JOINTS",
    "MANN_PARTS",
    "RGBD_DOG_JOINTS",
    "RGBD_DOG_PARENTS",
    "RGBD_DOG_PARTS",
    "RGBD_DOG_W1",
    "RGBD_DOG_EARS",
    "RGBD_DOG_TRANSLATING",
    "MANN_TO_RGBD_DOG",
    "mann_skeleton",
    "mann_w1",
    "rgbd_dog_skeleton",
    "rgbd_dog_w1",
    "rgbd_dog_parts",
    "part_of_joint",
]

#: The four legs, in the tree's leaf order (the one place these names are written; the rest of the tree
#: and of the code reads them from here).
LEGS = ("back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg")
#: The seven leaves of the dog tree, in the tree's leaf order (X1..X7).
LEAF_NAMES = ("tail", *LEGS, "spine", "head")

_ROT = ("Zrotation", "Xrotation", "Yrotation")
_POS = ("Xposition", "Yposition", "Zposition")

# ---------------------------------------------------------------------------------------------------- MANN
# (name, parent, OFFSET in cm as printed in the MANN BVH files)
_MANN = (
    ("Hips", None, (0.0, 0.0, 0.0)),  # the files' root OFFSET varies per clip and is not used
    ("Spine", "Hips", (0.0, 0.0, 0.0)),
    ("Spine1", "Spine", (19.0, 0.0, 0.0)),
    ("Neck", "Spine1", (22.5, 0.6, 0.0)),
    ("Head", "Neck", (14.0, 0.0308777, 0.0)),
    ("LeftShoulder", "Spine1", (19.8, 3.7, 4.3)),
    ("LeftArm", "LeftShoulder", (8.0, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (15.2, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (17.8, 0.0, 0.0)),
    ("RightShoulder", "Spine1", (19.8, 3.7, -4.3)),
    ("RightArm", "RightShoulder", (8.0, 0.0, 0.151654)),
    ("RightForeArm", "RightArm", (15.2, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (17.8, 0.0, 0.0)),
    ("LeftUpLeg", "Hips", (5.98425, -7.666, 4.78879)),
    ("LeftLeg", "LeftUpLeg", (16.0, 0.0, 0.0)),
    ("LeftFoot", "LeftLeg", (18.0, 0.0, 0.0)),
    ("RightUpLeg", "Hips", (5.98425, -7.66598, -4.78879)),
    ("RightLeg", "RightUpLeg", (16.0, 0.0, 0.0)),
    ("RightFoot", "RightLeg", (18.0, 0.0, 0.0)),
    ("Tail", "Hips", (6.83696, -0.722574, 0.0)),
    ("Tail1", "Tail", (12.0, 0.0, 0.0)),
)
# (parent, OFFSET in cm) of the six end sites, in file order
_MANN_SITES = (
    ("Head", (17.0, 0.0, 0.0)),
    ("LeftHand", (7.2, 0.0, 0.0)),
    ("RightHand", (7.2, 0.0, 0.0)),
    ("LeftFoot", (0.0, -10.8, 0.0)),
    ("RightFoot", (0.0, -10.8, 0.0)),
    ("Tail1", (12.0, 0.0, 0.0)),
)
MANN_JOINTS = tuple(n for n, _, _ in _MANN)

MANN_PARTS: dict[str, tuple[str, ...]] = {
    "tail": ("Tail", "Tail1"),
    "back_left_leg": ("LeftUpLeg", "LeftLeg", "LeftFoot"),
    "front_left_leg": ("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand"),
    "back_right_leg": ("RightUpLeg", "RightLeg", "RightFoot"),
    "front_right_leg": ("RightShoulder", "RightArm", "RightForeArm", "RightHand"),
    "spine": ("Hips", "Spine", "Spine1"),
    "head": ("Neck", "Head"),
}

# W1 by role, after the paper's vector: root and spine 5; a limb's base 0.8; the front limb's upper arm
# 0.5 and forearm 0.8 (as the paper's lArm, lForearm); the ends of limbs 1; tail 1; neck base 0.8, head 1
# (as the paper's neck01, head).
_MANN_W1 = {
    "Hips": 5.0, "Spine": 5.0, "Spine1": 5.0,
    "Neck": 0.8, "Head": 1.0,
    "LeftShoulder": 0.8, "LeftArm": 0.5, "LeftForeArm": 0.8, "LeftHand": 1.0,
    "RightShoulder": 0.8, "RightArm": 0.5, "RightForeArm": 0.8, "RightHand": 1.0,
    "LeftUpLeg": 0.8, "LeftLeg": 1.0, "LeftFoot": 1.0,
    "RightUpLeg": 0.8, "RightLeg": 1.0, "RightFoot": 1.0,
    "Tail": 1.0, "Tail1": 1.0,
}


def mann_skeleton() -> Skeleton:
    """The MANN dog skeleton: 21 joints, 6 end sites, metres (see the module notes)."""
    names = MANN_JOINTS
    index = {n: i for i, n in enumerate(names)}
    parents = np.array([-1 if p is None else index[p] for _, p, _ in _MANN])
    offsets = np.array([o for _, _, o in _MANN], dtype=np.float64) * 0.01
    channels = tuple((_POS + _ROT) if i == 0 else _ROT for i in range(len(names)))
    esp = np.array([index[p] for p, _ in _MANN_SITES])
    eso = np.array([o for _, o in _MANN_SITES], dtype=np.float64) * 0.01
    return Skeleton(names, parents, offsets, channels, esp, eso)


def mann_w1(include_end_sites: bool = False) -> np.ndarray:
    """``(21,)`` fitting weights W1 of the MANN joints (``(27,)`` with the end sites, which weigh 1 as
    ends of limbs, nose and tail tip)."""
    w = np.array([_MANN_W1[n] for n in MANN_JOINTS])
    if include_end_sites:
        w = np.concatenate([w, np.ones(len(_MANN_SITES))])
    return w


# ------------------------------------------------------------------------------------------------ RGBD-Dog
RGBD_DOG_JOINTS = (
    "root", "spine01", "spine02",
    "lShoulder", "lArm", "lForearm", "lWrist", "lHand", "lFinger",
    "rShoulder", "rArm", "rForearm", "rWrist", "rHand", "rFinger",
    "neck01", "neck02", "neck03", "neck04", "head", "nose",
    "lEarInner", "lEarOuter", "rEarInner", "rEarOuter",
    "lLeg", "lLowerLeg", "lAnkle", "lFoot", "lToe",
    "rLeg", "rLowerLeg", "rAnkle", "rFoot", "rToe",
    "tailBase", "tail1", "tail2", "tail3", "tail4", "tail5", "tail6", "tailEnd",
)  # fmt: skip
RGBD_DOG_PARENTS = (
    -1, 0, 1, 2, 3, 4, 5, 6, 7, 2, 9, 10, 11, 12, 13, 2, 15, 16, 17, 18, 19, 19, 21, 19, 23,
    0, 25, 26, 27, 28, 0, 30, 31, 32, 33, 0, 35, 36, 37, 38, 39, 40, 41,
)  # fmt: skip
#: The paper's W1, in joint index order.
RGBD_DOG_W1 = (
    5, 5, 5, 0.8, 0.5, 0.8, 1, 1, 1, 0.8, 0.5, 0.8, 1, 1, 1,
    0.8, 0.5, 0.5, 0.8, 1, 1, 0.1, 0, 0.1, 0, 0.8, 1, 1, 1, 1, 0.8, 1, 1, 1, 1, 1, 1, 1, 1,
    1, 1, 1, 1,
)  # fmt: skip
RGBD_DOG_EARS = ("lEarInner", "lEarOuter", "rEarInner", "rEarOuter")
#: Joints with position channels besides the root.
RGBD_DOG_TRANSLATING = ("lShoulder", "rShoulder", "lEarInner", "rEarInner")

RGBD_DOG_PARTS: dict[str, tuple[str, ...]] = {
    "tail": ("tailBase", "tail1", "tail2", "tail3", "tail4", "tail5", "tail6", "tailEnd"),
    "back_left_leg": ("lLeg", "lLowerLeg", "lAnkle", "lFoot", "lToe"),
    "front_left_leg": ("lShoulder", "lArm", "lForearm", "lWrist", "lHand", "lFinger"),
    "back_right_leg": ("rLeg", "rLowerLeg", "rAnkle", "rFoot", "rToe"),
    "front_right_leg": ("rShoulder", "rArm", "rForearm", "rWrist", "rHand", "rFinger"),
    "spine": ("root", "spine01", "spine02"),
    "head": ("neck01", "neck02", "neck03", "neck04", "head", "nose") + RGBD_DOG_EARS,
}

# Rest offsets (metres, in the parent's frame, Y up, facing +x) of a medium dog standing square: the
# pelvis (root) and withers (spine02) about 0.54 m / 0.52 m above the paws, the back 0.30 m long, the
# neck rising forward, legs straight below their bases with the elbow behind and the hock behind.
_RGBD_OFFSETS = {
    "root": (0.0, 0.0, 0.0),
    "spine01": (0.15, 0.0, 0.0),
    "spine02": (0.15, -0.02, 0.0),
    "lShoulder": (0.05, -0.02, 0.06),  # scapula, below and beside the withers
    "lArm": (0.04, -0.12, 0.0),  # shoulder joint
    "lForearm": (-0.02, -0.15, 0.0),  # elbow
    "lWrist": (0.0, -0.16, 0.0),  # carpus
    "lHand": (0.02, -0.05, 0.0),  # metacarpus to the paw pad
    "lFinger": (0.04, -0.02, 0.0),  # toe tips
    "neck01": (0.06, 0.04, 0.0),
    "neck02": (0.05, 0.04, 0.0),
    "neck03": (0.05, 0.04, 0.0),
    "neck04": (0.04, 0.03, 0.0),
    "head": (0.03, 0.02, 0.0),  # skull base
    "nose": (0.18, -0.04, 0.0),
    "lEarInner": (0.02, 0.07, 0.04),  # ear base
    "lEarOuter": (-0.02, 0.06, 0.03),  # ear tip
    "lLeg": (-0.02, -0.05, 0.06),  # hip joint
    "lLowerLeg": (0.06, -0.18, 0.0),  # stifle
    "lAnkle": (-0.10, -0.16, 0.0),  # hock
    "lFoot": (0.01, -0.12, 0.0),  # metatarsus to the paw pad
    "lToe": (0.05, -0.03, 0.0),  # toe tips
    "tailBase": (-0.06, 0.02, 0.0),
    "tail1": (-0.05, 0.0, 0.0),
    "tail2": (-0.05, -0.015, 0.0),
    "tail3": (-0.05, -0.015, 0.0),
    "tail4": (-0.05, -0.015, 0.0),
    "tail5": (-0.05, -0.015, 0.0),
    "tail6": (-0.05, -0.015, 0.0),
    "tailEnd": (-0.04, -0.015, 0.0),
}


def _rgbd_offset(name: str) -> tuple[float, float, float]:
    if name in _RGBD_OFFSETS:
        return _RGBD_OFFSETS[name]
    mirror = "l" + name[1:]  # right side: the left side mirrored in z
    x, y, z = _RGBD_OFFSETS[mirror]
    return (x, y, -z)


def rgbd_dog_skeleton() -> Skeleton:
    """The RGBD-Dog 43-joint skeleton with this project's default rest offsets (see the module notes).

    Channels: root ``X/Y/Zposition Zrotation Xrotation Yrotation``; the translating joints
    (:data:`RGBD_DOG_TRANSLATING`) the same six; all others ``Zrotation Xrotation Yrotation``.
    No end sites (the chain ends nose, toes, ear tips and tail end are joints).
    """
    offsets = np.array([_rgbd_offset(n) for n in RGBD_DOG_JOINTS], dtype=np.float64)
    channels = tuple(
        (_POS + _ROT) if (i == 0 or n in RGBD_DOG_TRANSLATING) else _ROT for i, n in enumerate(RGBD_DOG_JOINTS)
    )
    return Skeleton(RGBD_DOG_JOINTS, np.array(RGBD_DOG_PARENTS), offsets, channels)


def rgbd_dog_w1() -> np.ndarray:
    """``(43,)`` the paper's fitting weights W1, in joint index order."""
    return np.array(RGBD_DOG_W1, dtype=np.float64)


def rgbd_dog_parts(include_ears: bool = True) -> dict[str, tuple[str, ...]]:
    """The RGBD-Dog partition into the seven leaves; without the ears when ``include_ears`` is false."""
    if include_ears:
        return dict(RGBD_DOG_PARTS)
    return {k: tuple(n for n in v if n not in RGBD_DOG_EARS) for k, v in RGBD_DOG_PARTS.items()}


def part_of_joint(parts: dict[str, tuple[str, ...]]) -> dict[str, str]:
    """Invert a partition: joint name -> leaf name (``ValueError`` if a joint is in two leaves)."""
    out: dict[str, str] = {}
    for leaf, names in parts.items():
        for n in names:
            if n in out:
                raise ValueError(f"joint {n!r} is in two parts: {out[n]!r} and {leaf!r}")
            out[n] = leaf
    return out


#: MANN joint or end-site name (``Skeleton.end_site_names``) -> the RGBD-Dog joint at the same place on
#: the body. MANN's ``Spine`` sits on the hips and ``Tail1`` at mid-tail: they have no counterpart.
MANN_TO_RGBD_DOG: dict[str, str] = {
    "Hips": "root",
    "Spine1": "spine02",
    "Neck": "neck01",
    "Head": "head",
    "HeadSite": "nose",
    "LeftShoulder": "lShoulder",
    "LeftArm": "lArm",
    "LeftForeArm": "lForearm",
    "LeftHand": "lWrist",
    "LeftHandSite": "lHand",
    "RightShoulder": "rShoulder",
    "RightArm": "rArm",
    "RightForeArm": "rForearm",
    "RightHand": "rWrist",
    "RightHandSite": "rHand",
    "LeftUpLeg": "lLeg",
    "LeftLeg": "lLowerLeg",
    "LeftFoot": "lAnkle",
    "LeftFootSite": "lFoot",
    "RightUpLeg": "rLeg",
    "RightLeg": "rLowerLeg",
    "RightFoot": "rAnkle",
    "RightFootSite": "rFoot",
    "Tail": "tailBase",
    "Tail1Site": "tailEnd",
}
