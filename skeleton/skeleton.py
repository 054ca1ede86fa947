"""Skeleton (topology, rest offsets, channel layout) and Motion (local rotations over time).

Conventions
-----------
- Lengths are metres, arrays are float64, batch-first.
- Joints are in topological order: ``parents[0] == -1`` (the only root) and ``0 <= parents[i] < i``.
- ``offsets[j]`` is joint ``j``'s rest position in its parent's frame (BVH ``OFFSET``). The root's offset
  is kept for writing files but is *not* part of the root's position: the root's world position is the
  motion's ``root_translation`` (the MANN convention, see :func:`skeleton.read_bvh`).
- A joint with position channels has its local translation given by the motion
  (``Motion.joint_translations``) *instead of* its offset (the same rule as the root's).
- ``channels[j]`` are BVH channel names (``"Xposition"``, ``"Zrotation"``, ...). The rotation channels of a
  joint compose in channel order, intrinsic: ``Zrotation Xrotation Yrotation`` gives
  ``R = Rz(z) @ Rx(x) @ Ry(y)``. A joint with fewer than three rotation channels has its order completed
  by the missing axes (in X, Y, Z order) with zero angles, see :meth:`Skeleton.euler_order`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Skeleton", "Motion", "CHANNEL_NAMES", "default_channels", "end_site_names"]


def end_site_names(names: Sequence[str], end_site_parents: Sequence[int] | np.ndarray) -> tuple[str, ...]:
    """The one naming of end sites: the parent joint's name + ``"Site"``, numbered from the second site
    of a joint on (``"Head"`` -> ``"HeadSite"``, ``"HeadSite2"``)."""
    counts: dict[int, int] = {}
    out = []
    for p in np.asarray(end_site_parents, dtype=np.int64).tolist():
        k = counts.get(p, 0)
        counts[p] = k + 1
        out.append(f"{names[p]}Site" + (str(k + 1) if k else ""))
    return tuple(out)

#: Every channel name a skeleton may carry.
CHANNEL_NAMES = (
    "Xposition",
    "Yposition",
    "Zposition",
    "Xrotation",
    "Yrotation",
    "Zrotation",
)


def default_channels(num_joints: int, order: str = "ZXY") -> tuple[tuple[str, ...], ...]:
    """The MANN-style channel layout: root ``X/Y/Zposition`` + rotations, other joints rotations only.

    Parameters
    ----------
    num_joints
        Number of joints ``J``.
    order
        Euler order of every joint (three distinct letters of ``XYZ``), intrinsic, channel order.
    """
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"order must be a permutation of 'XYZ', got {order!r}")
    rot = tuple(f"{a}rotation" for a in order)
    return tuple((("Xposition", "Yposition", "Zposition") + rot) if j == 0 else rot for j in range(num_joints))


def _frozen_array(value: Any, dtype: Any, shape_desc: str, what: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be array-like {shape_desc}: {exc}") from None
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A joint hierarchy with rest offsets and a BVH channel layout. Immutable and validated.

    Parameters
    ----------
    names
        Joint names, unique, ``J`` of them.
    parents
        ``(J,)`` int, ``-1`` for the root (joint 0 only), ``0 <= parents[i] < i`` otherwise.
    offsets
        ``(J, 3)`` float64 metres, each joint's rest position in its parent's frame.
    channels
        Per joint, a tuple of BVH channel names from :data:`CHANNEL_NAMES` (no repeats). ``None``: the
        MANN layout (:func:`default_channels`).
    end_site_parents
        ``(E,)`` int, the joint each end site hangs from.
    end_site_offsets
        ``(E, 3)`` float64 metres, the end sites' positions in their parents' frames.

    Notes
    -----
    Equality compares names, parents, channels and end-site parents, and offsets exactly; use
    :meth:`allclose` for a tolerance.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    # None (the default) is replaced by default_channels(J) in __post_init__: never None afterwards
    channels: tuple[tuple[str, ...], ...] = None  # type: ignore[assignment]
    end_site_parents: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    end_site_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        names = tuple(self.names)
        seen = _check_names(names)
        J = len(names)
        parents = _check_parents(self.parents, names)
        offsets = _frozen_array(self.offsets, np.float64, "(J, 3)", "offsets")
        if offsets.shape != (J, 3):
            raise ValueError(f"offsets must have shape ({J}, 3), got {offsets.shape}")
        if not np.all(np.isfinite(offsets)):
            bad = int(np.flatnonzero(~np.isfinite(offsets).all(axis=1))[0])
            raise ValueError(f"offsets of joint {bad} ({names[bad]!r}) are not finite: {offsets[bad]}")
        channels = _check_channels(self.channels, names)
        esp, eso = _check_end_sites(self.end_site_parents, self.end_site_offsets, J)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "end_site_parents", esp)
        object.__setattr__(self, "end_site_offsets", eso)
        object.__setattr__(self, "_index", seen)
        object.__setattr__(self, "_tensor_cache", {})

    def as_torch(self, what: str, dtype: Any, device: Any = None) -> Any:
        """A cached, read-only-by-convention torch copy of ``offsets``, ``end_site_offsets`` or
        ``end_site_parents`` in ``dtype`` on ``device`` (forward kinematics reads these every call)."""
        import torch

        if what not in ("offsets", "end_site_offsets", "end_site_parents"):
            raise ValueError(f"as_torch: what must be 'offsets', 'end_site_offsets' or 'end_site_parents', got {what!r}")
        key = (what, dtype, str(device))
        cache = self._tensor_cache  # type: ignore[attr-defined]
        t = cache.get(key)
        if t is None:
            t = torch.tensor(np.array(getattr(self, what)), dtype=dtype, device=device)
            cache[key] = t
        return t

    # ------------------------------------------------------------------ basic properties
    @property
    def num_joints(self) -> int:
        """Number of joints ``J``."""
        return len(self.names)

    @property
    def num_end_sites(self) -> int:
        """Number of end sites ``E``."""
        return int(self.end_site_parents.shape[0])

    @property
    def end_site_names(self) -> tuple[str, ...]:
        """Names of the end sites: the parent's name + ``"Site"`` (numbered when a joint has several)."""
        return end_site_names(self.names, self.end_site_parents)

    @property
    def point_names(self) -> tuple[str, ...]:
        """The joints' names, then the end sites' (the order of ``positions(include_end_sites=True)``)."""
        return tuple(self.names) + self.end_site_names

    @property
    def num_channels(self) -> int:
        """Total number of BVH channels (columns of a MOTION row)."""
        return sum(len(c) for c in self.channels)

    @property
    def translating(self) -> np.ndarray:
        """``(J,)`` bool: joints that carry position channels."""
        return np.array([any(c.endswith("position") for c in chs) for chs in self.channels], dtype=bool)

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (``KeyError`` naming the known joints otherwise)."""
        try:
            return self._index[name]  # type: ignore[attr-defined]
        except KeyError:
            raise KeyError(f"no joint {name!r}; joints are {list(self.names)}") from None

    def indices(self, names: Sequence[str]) -> np.ndarray:
        """``(K,)`` int indices of several joints."""
        return np.array([self.index(n) for n in names], dtype=np.int64)

    def children(self, j: int) -> tuple[int, ...]:
        """Indices of the joints whose parent is ``j``."""
        self._check_joint(j)
        return tuple(int(i) for i in np.flatnonzero(self.parents == j))

    def rotation_axes(self, j: int) -> str:
        """The axes of joint ``j``'s rotation channels in channel order, e.g. ``"ZXY"`` (may be shorter)."""
        self._check_joint(j)
        return "".join(c[0] for c in self.channels[j] if c.endswith("rotation"))

    def euler_order(self, j: int) -> str:
        """Joint ``j``'s Euler order: its rotation channel axes in channel order (intrinsic), completed
        by any missing axes in X, Y, Z order (whose angles are zero in a file), e.g. ``"ZXY"``."""
        axes = self.rotation_axes(j)
        return axes + "".join(a for a in "XYZ" if a not in axes)

    def _check_joint(self, j: int) -> None:
        if not -self.num_joints <= j < self.num_joints:
            raise IndexError(f"joint index {j} out of range for {self.num_joints} joints")

    # ------------------------------------------------------------------ derived skeletons
    def with_offsets(self, offsets: np.ndarray, end_site_offsets: np.ndarray | None = None) -> Skeleton:
        """The same skeleton with other rest offsets ``(J, 3)`` metres (and optionally end sites ``(E, 3)``)."""
        return Skeleton(
            self.names,
            self.parents,
            offsets,
            self.channels,
            self.end_site_parents,
            self.end_site_offsets if end_site_offsets is None else end_site_offsets,
        )

    def with_channels(self, channels: Sequence[Sequence[str]]) -> Skeleton:
        """The same skeleton with another channel layout."""
        return Skeleton(
            self.names, self.parents, self.offsets, tuple(tuple(c) for c in channels),
            self.end_site_parents, self.end_site_offsets,
        )

    def bone_lengths(self) -> np.ndarray:
        """``(J,)`` metres: the length of the bone from each joint's parent to the joint (0 for the root)."""
        out = np.linalg.norm(self.offsets, axis=1)
        out[0] = 0.0
        return out

    def end_site_lengths(self) -> np.ndarray:
        """``(E,)`` metres: the length of each end site's bone."""
        return np.linalg.norm(self.end_site_offsets, axis=1)

    def rest_positions(self, include_end_sites: bool = False) -> np.ndarray:
        """``(J[+E], 3)`` metres: world positions in the rest pose with the root at the origin."""
        pos = np.zeros((self.num_joints, 3))
        for j in range(1, self.num_joints):
            pos[j] = pos[self.parents[j]] + self.offsets[j]
        if include_end_sites:
            pos = np.concatenate([pos, pos[self.end_site_parents] + self.end_site_offsets])
        return pos

    # ------------------------------------------------------------------ comparisons
    def same_topology(self, other: Skeleton) -> bool:
        """True when names, parents, channels and end-site parents are equal (offsets may differ)."""
        return (
            self.names == other.names
            and np.array_equal(self.parents, other.parents)
            and self.channels == other.channels
            and np.array_equal(self.end_site_parents, other.end_site_parents)
        )

    def allclose(self, other: Skeleton, atol: float = 1e-9) -> bool:
        """Same topology and offsets equal within ``atol`` metres."""
        return (
            self.same_topology(other)
            and np.allclose(self.offsets, other.offsets, rtol=0, atol=atol)
            and np.allclose(self.end_site_offsets, other.end_site_offsets, rtol=0, atol=atol)
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Skeleton):
            return NotImplemented
        return (
            self.same_topology(other)
            and np.array_equal(self.offsets, other.offsets)
            and np.array_equal(self.end_site_offsets, other.end_site_offsets)
        )

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Skeleton({self.num_joints} joints, {self.num_end_sites} end sites, root {self.names[0]!r})"


def _rotation_error(R: np.ndarray) -> np.ndarray:
    """``(...)``: how far ``(..., 3, 3)`` matrices are from rotations: unit columns, the first two
    orthogonal and the third their cross product (so the determinant is +1). Elementwise, cheap."""
    c0, c1, c2 = R[..., :, 0], R[..., :, 1], R[..., :, 2]
    e = np.abs((c0 * c0).sum(-1) - 1.0)
    e = np.maximum(e, np.abs((c1 * c1).sum(-1) - 1.0))
    e = np.maximum(e, np.abs((c0 * c1).sum(-1)))
    e = np.maximum(e, np.abs(np.cross(c0, c1) - c2).max(-1))
    return e



def _check_names(names: tuple[str, ...]) -> dict[str, int]:
    """Joint name -> index; names non-empty, without spaces, unique; at least one."""
    for i, n in enumerate(names):
        if not isinstance(n, str) or not n or n != n.strip() or any(c.isspace() for c in n):
            raise ValueError(f"joint {i}: name must be a non-empty string without spaces, got {n!r}")
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in seen:
            raise ValueError(f"duplicate joint name {n!r} (joints {seen[n]} and {i})")
        seen[n] = i
    if not names:
        raise ValueError("a skeleton needs at least one joint")
    return seen


def _check_parents(raw: Any, names: tuple[str, ...]) -> np.ndarray:
    """``(J,)`` parents, frozen: joint 0 the root, every other joint's parent before it."""
    J = len(names)
    parents = _frozen_array(raw, np.int64, "(J,)", "parents")
    if parents.shape != (J,):
        raise ValueError(f"parents must have shape ({J},) to match names, got {parents.shape}")
    if parents[0] != -1:
        raise ValueError(f"joint 0 ({names[0]!r}) must be the root (parent -1), got parent {parents[0]}")
    for i in range(1, J):
        if not 0 <= parents[i] < i:
            raise ValueError(
                f"joint {i} ({names[i]!r}): parent must be in [0, {i}) (parents before children, "
                f"one root), got {parents[i]}"
            )
    return parents


def _check_channels(raw: Any, names: tuple[str, ...]) -> tuple[tuple[str, ...], ...]:
    """Each joint's BVH channels (default: :func:`default_channels`), known names, none repeated."""
    J = len(names)
    channels = default_channels(J) if raw is None else tuple(tuple(c) for c in raw)
    if len(channels) != J:
        raise ValueError(f"channels must have one entry per joint ({J}), got {len(channels)}")
    for j, chs in enumerate(channels):
        for c in chs:
            if c not in CHANNEL_NAMES:
                raise ValueError(
                    f"joint {j} ({names[j]!r}): unknown channel {c!r}; expected one of {CHANNEL_NAMES}"
                )
        if len(set(chs)) != len(chs):
            raise ValueError(f"joint {j} ({names[j]!r}): repeated channel in {chs}")
    return channels


def _check_end_sites(raw_parents: Any, raw_offsets: Any, J: int) -> tuple[np.ndarray, np.ndarray]:
    """End-site parents ``(E,)`` (joint indices) and offsets ``(E, 3)`` (finite), frozen."""
    esp = _frozen_array(raw_parents, np.int64, "(E,)", "end_site_parents").reshape(-1)
    eso = _frozen_array(raw_offsets, np.float64, "(E, 3)", "end_site_offsets")
    if eso.size == 0:
        eso = np.zeros((0, 3))
        eso.setflags(write=False)
    if eso.shape != (esp.shape[0], 3):
        raise ValueError(
            f"end_site_offsets must have shape ({esp.shape[0]}, 3) to match end_site_parents, got {eso.shape}"
        )
    if esp.size and (esp.min() < 0 or esp.max() >= J):
        raise ValueError(f"end_site_parents must be joint indices in [0, {J}), got {esp.tolist()}")
    if not np.all(np.isfinite(eso)):
        raise ValueError("end_site_offsets are not finite")
    esp.setflags(write=False)
    return esp, eso

@dataclass(frozen=True, eq=False)
class Motion:
    """A motion of a skeleton: local joint rotations and the root's position over ``T`` frames.

    Parameters
    ----------
    skeleton
        The skeleton moved.
    rotations
        ``(T, J, 3, 3)`` float64 local rotation matrices (rotation of each joint in its parent's frame).
    root_translation
        ``(T, 3)`` metres, the root's world position (its offset is not added).
    joint_translations
        ``(T, J, 3)`` metres or ``None``: the local translations of the non-root joints with position
        channels, used *instead of* their offsets; rows of other joints are ignored (readers fill them
        with the offsets). ``None`` when no non-root joint translates.
    fps
        Frames per second.
    name
        A label (readers use the file's stem).
    channel_values
        ``(T, C)`` or ``None``: the BVH channel values exactly as read (angles in degrees, positions in
        the file's unit), in the skeleton's channel order, so that writing back what was read reproduces
        the file's numbers. :func:`skeleton.write_bvh` uses them only while they still agree with
        ``rotations``/``root_translation``.
    channel_scale
        Metres per unit of the position values in ``channel_values`` (0.01 for a centimetre file).
    """

    skeleton: Skeleton
    rotations: np.ndarray
    root_translation: np.ndarray
    joint_translations: np.ndarray | None = None
    fps: float = 60.0
    name: str = ""
    channel_values: np.ndarray | None = None
    channel_scale: float | None = None

    def __post_init__(self) -> None:
        sk = self.skeleton
        if not isinstance(sk, Skeleton):
            raise ValueError(f"skeleton must be a Skeleton, got {type(sk).__name__}")
        J = sk.num_joints
        rot = _frozen_array(self.rotations, np.float64, "(T, J, 3, 3)", "rotations")
        if rot.ndim != 4 or rot.shape[1:] != (J, 3, 3):
            raise ValueError(f"rotations must have shape (T, {J}, 3, 3), got {rot.shape}")
        T = rot.shape[0]
        if not np.all(np.isfinite(rot)):
            t, j = np.argwhere(~np.isfinite(rot).all(axis=(2, 3)))[0]
            raise ValueError(f"rotation of joint {sk.names[j]!r} at frame {t} is not finite")
        if T:
            err = _rotation_error(rot)
            bad = err > 1e-5
            if bad.any():
                t, j = np.argwhere(bad)[0]
                raise ValueError(
                    f"rotation of joint {sk.names[j]!r} at frame {t} is not a rotation matrix "
                    f"(orthonormality / right-handedness error {err[t, j]:.2e})"
                )
        root = _frozen_array(self.root_translation, np.float64, "(T, 3)", "root_translation")
        if root.shape != (T, 3):
            raise ValueError(f"root_translation must have shape ({T}, 3), got {root.shape}")
        if not np.all(np.isfinite(root)):
            raise ValueError(f"root_translation is not finite at frame {int(np.argwhere(~np.isfinite(root))[0, 0])}")
        jt = self.joint_translations
        if jt is not None:
            jt = _frozen_array(jt, np.float64, "(T, J, 3)", "joint_translations")
            if jt.shape != (T, J, 3):
                raise ValueError(f"joint_translations must have shape ({T}, {J}, 3), got {jt.shape}")
            if not np.all(np.isfinite(jt)):
                raise ValueError("joint_translations are not finite")
        fps = float(self.fps)
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")
        cv = self.channel_values
        if cv is not None:
            cv = _frozen_array(cv, np.float64, "(T, C)", "channel_values")
            if cv.shape != (T, sk.num_channels):
                raise ValueError(f"channel_values must have shape ({T}, {sk.num_channels}), got {cv.shape}")
            if self.channel_scale is None or not float(self.channel_scale) > 0:
                raise ValueError("channel_scale (metres per file unit) must be given with channel_values")
        object.__setattr__(self, "rotations", rot)
        object.__setattr__(self, "root_translation", root)
        object.__setattr__(self, "joint_translations", jt)
        object.__setattr__(self, "fps", fps)
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "channel_values", cv)
        object.__setattr__(
            self, "channel_scale", None if self.channel_scale is None else float(self.channel_scale)
        )

    @property
    def num_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.rotations.shape[0])

    def slice(self, start: int | None = None, stop: int | None = None, step: int = 1) -> Motion:
        """Frames ``start:stop:step`` (the frame rate is divided by ``step``)."""
        if int(step) != step or step < 1:
            raise ValueError(f"step must be a positive integer, got {step}")
        s = slice(start, stop, int(step))
        return Motion(
            self.skeleton,
            self.rotations[s],
            self.root_translation[s],
            None if self.joint_translations is None else self.joint_translations[s],
            self.fps / step,
            self.name,
            None if self.channel_values is None else self.channel_values[s],
            self.channel_scale,
        )

    def subsample(self, step: int) -> Motion:
        """Every ``step``-th frame, starting at frame 0 (the frame rate is divided by ``step``)."""
        return self.slice(step=step)

    def positions(self, include_end_sites: bool = False) -> np.ndarray:
        """``(T, J[+E], 3)`` metres: world joint positions (then end sites) by forward kinematics."""
        import torch

        from .kinematics import forward_kinematics

        with torch.no_grad():
            out = forward_kinematics(
                self.skeleton,
                torch.tensor(self.rotations),
                torch.tensor(self.root_translation),
                joint_translations=None
                if self.joint_translations is None
                else torch.tensor(self.joint_translations),
                include_end_sites=include_end_sites,
            )
        return out.numpy()

    def __repr__(self) -> str:
        return f"Motion({self.name!r}, {self.num_frames} frames at {self.fps:g} fps, {self.skeleton!r})"
