"""Motion <-> the data matrix ``Y`` of an H-GPLVM, with columns grouped by body part.

Layout of one row (one frame)
-----------------------------
For each part in the leaf order (``tail, back_left_leg, front_left_leg, back_right_leg, front_right_leg,
spine, head`` for a dog; any order given), the columns of its joints in joint order; the root joint
belongs to one part (the dog's ``spine``) and contributes first its **height** (metres, the root's
vertical position) and then its **orientation relative to the heading**. Every other joint contributes
its local rotation. The horizontal position and the heading (the rotation about the vertical axis) are
removed and returned separately (:class:`Heading`), so ``Y`` does not change when the whole motion is
rotated about the vertical and moved horizontally. ``Y`` is not centred (the GP model centres).

Heading
-------
The world is Y up. The heading of a root rotation ``R`` is the angle ``theta`` of the rotation about the
vertical nearest to ``R`` (maximising ``trace(Ry(theta)^T R)``)::

    theta = atan2(R[0, 2] - R[2, 0], R[0, 0] + R[2, 2])

which is the direction of the sum of two forward estimates: the horizontal projection of the root's
local x axis and its local (lateral) z axis rotated by 90 degrees about the vertical (``up x z``). Either
alone fails on the MANN dog: the hip's x axis points straight down when the dog sits (the heading read
from it flips), and the lateral z axis turns vertical when it lies on its side (measured in
``bench/bench_features.py``). The sum is degenerate only for a root turned upside down (its local y
axis pointing straight down), which the MANN training clips never reach.
``heading_angle(Ry(a) @ R) = heading_angle(R) + a`` exactly, so the invariance holds for any motion.
The heading is the root frame's: MANN's dog faces -x of its hip frame (its ``Spine`` joint turns about
180 degrees), so it walks towards ``heading + pi``.

Rotation representation (chosen by measurement)
-----------------------------------------------
``"sixd"`` (default): the first two columns of the rotation matrix (Zhou et al. 2019), 6 columns,
Gram-Schmidt back. ``"axis_angle"``: the rotation vector of ``R_ref^T R`` relative to a per-joint
reference (the mean rotation of training data), 3 columns. ``"quaternion"``: the unit quaternion of
``R_ref^T R`` with the sign fixed to ``w >= 0``, 4 columns, normalised back. ``"euler"``: the joint's
own channel-order Euler angles in radians (a baseline only).

The default is ``"sixd"``, chosen by measurement on the MANN training clips (``bench/bench_features.py``;
figures in "skeleton: feature representation" of ``bench/RESULTS.md``; test clips never used):

- all four invert exactly (features -> inverse -> FK within 3e-15 m);
- a PCA of the features (columns centred, each part scaled by its RMS as the H-GPLVM's leaves see them;
  5, 10, 20 components, or 3 per part; interleaved held-out frames and 5-fold held-out clips)
  reconstructs held-out frames about as well for quaternions and 6-D (quaternions a little ahead on
  average), somewhat worse for axis-angle and much worse for Euler angles;
- on the few frames where some joint is far (more than 2.5 rad) from its mean rotation (the tail and the
  right upper arm), 6-D is the best;
- axis-angle and quaternions relative to the mean jump at 180 degrees from the mean (joint-frame
  pairs of the training clips whose columns jump by more than 1 while the joint turns less than 0.2 rad),
  Euler angles at their +-180 degree wrap and gimbal lock; 6-D never.

The figures behind each point are in that section of ``bench/RESULTS.md``.

No form wins everywhere; 6-D is the default for having no cut at a 2 % average cost on a linear model:
a GP leaf is a smooth map of its latent and cannot follow a jump, and the frames near the cut are where
the other forms lose. ``"quaternion"`` (with ``reference=`` training motions) is the runner-up.

Joints without columns (a documented rule)
------------------------------------------
A joint that has no children and no end sites moves no position, so its rotation is not represented.
Joints named in ``exclude`` or in no part (e.g. RGBD-Dog's ears, whose weight W1 is 0 or 0.1 and which
the dog model leaves out: ``rgbd_dog_parts(include_ears=False)``) have no columns either. The inverse
gives both kinds their reference rotation (identity unless a reference is given). Local translations of non-root joints (RGBD-Dog's shoulders and inner
ears carry position channels) are not features: the inverse uses the rest offsets, and
:meth:`FeatureLayout.to_features` refuses a motion whose joint translations differ from the offsets
unless ``ignore_joint_translations=True``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from . import rotations as rot
from .dogs import LEAF_NAMES
from .skeleton import Motion, Skeleton

__all__ = [
    "DOG_LEAF_ORDER",
    "REPRESENTATIONS",
    "FeatureLayout",
    "Heading",
    "heading_angle",
    "yaw_matrix",
    "mean_rotations",
]

#: The leaf order of the dog tree (RGBD-Dog, Fig. 14): X1 .. X7.
DOG_LEAF_ORDER = LEAF_NAMES

#: Rotation representations and their number of columns per joint.
REPRESENTATIONS: dict[str, int] = {"sixd": 6, "axis_angle": 3, "quaternion": 4, "euler": 3}


# ---------------------------------------------------------------------------------------------- heading
def heading_angle(root_rotation: Any) -> Any:
    """Heading ``(...,)`` radians of root rotations ``(..., 3, 3)`` (world Y up), see the module docstring.

    numpy in, numpy out; torch in, torch out.
    """
    R = root_rotation
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"root rotations must have shape (..., 3, 3), got {tuple(R.shape)}")
    if isinstance(R, torch.Tensor):
        return torch.atan2(R[..., 0, 2] - R[..., 2, 0], R[..., 0, 0] + R[..., 2, 2])
    R = np.asarray(R, dtype=np.float64)
    return np.arctan2(R[..., 0, 2] - R[..., 2, 0], R[..., 0, 0] + R[..., 2, 2])


def yaw_matrix(angle: Any) -> Any:
    """Rotations ``(..., 3, 3)`` by ``angle`` ``(...,)`` radians about the vertical (world Y) axis."""
    if isinstance(angle, torch.Tensor):
        c, s = torch.cos(angle), torch.sin(angle)
        o, z = torch.ones_like(c), torch.zeros_like(c)
        return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).reshape(angle.shape + (3, 3))
    a = np.asarray(angle, dtype=np.float64)
    ca, sa = np.cos(a), np.sin(a)
    one, zero = np.ones_like(ca), np.zeros_like(ca)
    return np.stack([ca, zero, sa, zero, one, zero, -sa, zero, ca], axis=-1).reshape(a.shape + (3, 3))


@dataclass(frozen=True, eq=False)
class Heading:
    """What :meth:`FeatureLayout.to_features` removes from each frame.

    Parameters
    ----------
    angle
        ``(T,)`` radians, the heading of the root (rotation about world Y).
    position
        ``(T, 2)`` metres, the root's horizontal position ``(x, z)``.
    """

    angle: np.ndarray
    position: np.ndarray

    def __post_init__(self) -> None:
        a = np.array(self.angle, dtype=np.float64).reshape(-1)
        p = np.array(self.position, dtype=np.float64)
        if p.shape != (a.shape[0], 2):
            raise ValueError(f"position must have shape ({a.shape[0]}, 2), got {p.shape}")
        a.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "angle", a)
        object.__setattr__(self, "position", p)

    def __len__(self) -> int:
        return int(self.angle.shape[0])

    def __getitem__(self, index: Any) -> Heading:
        return Heading(np.atleast_1d(self.angle[index]), np.atleast_2d(self.position[index]))


def mean_rotations(rotations: Any) -> np.ndarray:
    """Chordal mean ``(J, 3, 3)`` of rotations ``(T, J, 3, 3)``: the rotation nearest their average matrix."""
    R = np.asarray(rotations, dtype=np.float64)
    if R.ndim != 4 or R.shape[-2:] != (3, 3) or R.shape[0] == 0:
        raise ValueError(f"rotations must have shape (T, J, 3, 3) with T > 0, got {R.shape}")
    M = R.mean(0)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


# ---------------------------------------------------------------------------------------------- layout
@dataclass(frozen=True, eq=False)
class FeatureLayout:
    """The column layout of ``Y`` for one skeleton and part partition (use :meth:`for_skeleton`).

    Attributes
    ----------
    skeleton
        The skeleton.
    parts
        Part name -> joint names, in column order.
    representation
        One of :data:`REPRESENTATIONS`.
    reference_rotations
        ``(J, 3, 3)``: the rotations that ``axis_angle`` and ``quaternion`` are relative to, and that
        joints without columns get back (the root's is relative to the heading).
    modelled
        ``(J,)`` bool: joints with rotation columns.
    part_columns
        Part -> ``(start, stop)``, contiguous, in ``parts`` order, covering ``0 .. num_columns``.
    joint_columns
        Joint name -> ``(start, stop)`` of its rotation columns (modelled joints only).
    height_column
        The column of the root's height.
    num_columns
        ``D``.
    """

    skeleton: Skeleton
    parts: Mapping[str, tuple[str, ...]]
    representation: str
    reference_rotations: np.ndarray
    modelled: np.ndarray
    ignore_joint_translations: bool = False
    part_columns: dict[str, tuple[int, int]] = field(init=False)
    joint_columns: dict[str, tuple[int, int]] = field(init=False)
    height_column: int = field(init=False)
    num_columns: int = field(init=False)
    # index arrays of the batched maps and a per-dtype/device tensor cache, derived in __post_init__
    _order: np.ndarray = field(init=False, repr=False)
    _others: np.ndarray = field(init=False, repr=False)
    _rot_cols: np.ndarray = field(init=False, repr=False)
    _perm: np.ndarray = field(init=False, repr=False)
    _euler_groups: dict[str, np.ndarray] = field(init=False, repr=False)
    _cache: dict[tuple[Any, ...], torch.Tensor] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        sk = self.skeleton
        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"unknown representation {self.representation!r}; choose from {list(REPRESENTATIONS)}")
        d = REPRESENTATIONS[self.representation]
        ref = np.array(self.reference_rotations, dtype=np.float64)
        if ref.shape != (sk.num_joints, 3, 3):
            raise ValueError(f"reference_rotations must have shape ({sk.num_joints}, 3, 3), got {ref.shape}")
        modelled = np.array(self.modelled, dtype=bool)
        cols: dict[str, tuple[int, int]] = {}
        jcols: dict[str, tuple[int, int]] = {}
        start = 0
        height = -1
        for part, joints in self.parts.items():
            s0 = start
            for name in joints:
                j = sk.index(name)
                if j == 0:
                    height = start
                    start += 1
                if modelled[j]:
                    jcols[name] = (start, start + d)
                    start += d
            cols[part] = (s0, start)
        ref.setflags(write=False)
        modelled.setflags(write=False)
        object.__setattr__(self, "parts", {k: tuple(v) for k, v in self.parts.items()})
        object.__setattr__(self, "reference_rotations", ref)
        object.__setattr__(self, "modelled", modelled)
        object.__setattr__(self, "part_columns", cols)
        object.__setattr__(self, "joint_columns", jcols)
        object.__setattr__(self, "height_column", height)
        object.__setattr__(self, "num_columns", start)
        # index tensors for the batched maps
        order = [sk.index(n) for n in jcols]  # modelled joints in column order
        rot_cols = np.array([list(range(*jcols[sk.names[j]])) for j in order], dtype=np.int64).reshape(-1, d)
        others = [j for j in range(sk.num_joints) if j not in set(order)]
        perm = np.empty(sk.num_joints, dtype=np.int64)
        perm[np.array(order + others, dtype=np.int64)] = np.arange(sk.num_joints)
        object.__setattr__(self, "_order", np.array(order, dtype=np.int64))
        object.__setattr__(self, "_others", np.array(others, dtype=np.int64))
        object.__setattr__(self, "_rot_cols", rot_cols)
        object.__setattr__(self, "_perm", perm)
        groups: dict[str, list[int]] = {}
        for k, j in enumerate(order):
            groups.setdefault(sk.euler_order(j), []).append(k)
        object.__setattr__(self, "_euler_groups", {o: np.array(v) for o, v in groups.items()})
        object.__setattr__(self, "_cache", {})

    # ------------------------------------------------------------------ construction
    @classmethod
    def for_skeleton(
        cls,
        skeleton: Skeleton,
        parts: Mapping[str, Sequence[str]],
        *,
        representation: str = "sixd",
        reference: Any = None,
        exclude: Sequence[str] = (),
        leaf_order: Sequence[str] | None = DOG_LEAF_ORDER,
        ignore_joint_translations: bool = False,
    ) -> FeatureLayout:
        """Build the layout of a skeleton and its part partition.

        Parameters
        ----------
        skeleton
            The skeleton (world Y up).
        parts
            Part name -> joint names; each joint in at most one part, the root in one. Joints in no part
            are excluded (as with ``exclude``), e.g. RGBD-Dog's ears with
            ``skeleton.dogs.rgbd_dog_parts(include_ears=False)``.
        representation
            ``"sixd"`` (default), ``"axis_angle"``, ``"quaternion"`` or ``"euler"``.
        reference
            ``None`` (identity rotations), ``(J, 3, 3)`` rotations, or motions (a :class:`Motion` or a
            sequence of them) whose per-joint chordal mean rotation (root: relative to the heading) is
            taken. Needed for a useful ``axis_angle``/``quaternion`` layout.
        exclude
            Joint names to give no columns (they get their reference rotation back).
        leaf_order
            The order of the parts' columns. Default: the dog tree's leaves (:data:`DOG_LEAF_ORDER`),
            which ``parts`` must then name exactly; ``None`` keeps ``parts``'s own order.
        ignore_joint_translations
            Let :meth:`to_features` drop non-root joint translations that differ from the offsets.
        """
        if not isinstance(skeleton, Skeleton):
            raise ValueError(f"skeleton must be a Skeleton, got {type(skeleton).__name__}")
        if leaf_order is not None:
            if set(parts) != set(leaf_order) or len(parts) != len(leaf_order):
                raise ValueError(f"parts must be exactly the leaves {list(leaf_order)}, got {list(parts)}")
            parts = {k: parts[k] for k in leaf_order}
        seen: dict[str, str] = {}
        for part, joints in parts.items():
            for name in joints:
                skeleton.index(name)  # KeyError naming the joints
                if name in seen:
                    raise ValueError(f"joint {name!r} is in two parts: {seen[name]!r} and {part!r}")
                seen[name] = part
        if skeleton.names[0] not in seen:
            raise ValueError(f"the root {skeleton.names[0]!r} must be in a part (the dog's 'spine')")
        exclude = tuple(exclude) + tuple(n for n in skeleton.names if n not in seen)
        for name in exclude:
            skeleton.index(name)
        if skeleton.names[0] in exclude:
            raise ValueError("the root cannot be excluded")
        # joints in each part in joint order
        parts = {p: tuple(sorted(js, key=skeleton.index)) for p, js in parts.items()}
        J = skeleton.num_joints
        has_children = np.zeros(J, dtype=bool)
        has_children[skeleton.parents[1:]] = True
        has_children[skeleton.end_site_parents] = True
        modelled = has_children.copy()
        modelled[0] = True
        modelled[[skeleton.index(n) for n in exclude]] = False
        ref = _reference(skeleton, reference)
        return cls(skeleton, {k: tuple(v) for k, v in parts.items()}, representation, ref, modelled,
                   ignore_joint_translations)

    def with_representation(self, representation: str) -> FeatureLayout:
        """The same layout with another rotation representation (same reference)."""
        return FeatureLayout(
            self.skeleton, self.parts, representation, self.reference_rotations, self.modelled,
            self.ignore_joint_translations,
        )

    # ------------------------------------------------------------------ info
    @property
    def column_names(self) -> tuple[str, ...]:
        """``D`` names: ``"<joint>.height"`` and ``"<joint>.<representation><k>"``."""
        names = [""] * self.num_columns
        names[self.height_column] = f"{self.skeleton.names[0]}.height"
        for j, (a, b) in self.joint_columns.items():
            for k in range(a, b):
                names[k] = f"{j}.{self.representation}{k - a}"
        return tuple(names)

    def __repr__(self) -> str:
        return (
            f"FeatureLayout({self.num_columns} columns, {self.representation}, "
            f"{int(self.modelled.sum())}/{self.skeleton.num_joints} joints, parts {list(self.parts)})"
        )

    def _ref(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        key = ("ref", dtype, str(device))
        if key not in self._cache:
            self._cache[key] = torch.tensor(self.reference_rotations, dtype=dtype, device=device)
        return self._cache[key]

    # ------------------------------------------------------------------ forward map
    def encode(self, local_rotations: Any, root_translation: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Features of poses (torch, batched, differentiable).

        Parameters
        ----------
        local_rotations
            ``(..., J, 3, 3)`` local rotations; the root's in the world.
        root_translation
            ``(..., 3)`` metres, the root's world position.

        Returns
        -------
        Y
            ``(..., D)``.
        heading
            ``(...,)`` radians.
        position
            ``(..., 2)`` metres, the root's horizontal ``(x, z)``.
        """
        R = rot.as_tensor(local_rotations)
        J = self.skeleton.num_joints
        if R.ndim < 3 or tuple(R.shape[-3:]) != (J, 3, 3):
            raise ValueError(f"local_rotations must have shape (..., {J}, 3, 3), got {tuple(R.shape)}")
        p = rot.as_tensor(root_translation, R.dtype).to(R.device)
        if tuple(p.shape) != tuple(R.shape[:-3]) + (3,):
            raise ValueError(f"root_translation must have shape {tuple(R.shape[:-3]) + (3,)}, got {tuple(p.shape)}")
        theta = heading_angle(R[..., 0, :, :])
        root_rel = yaw_matrix(-theta) @ R[..., 0, :, :]
        R = torch.cat([root_rel.unsqueeze(-3), R[..., 1:, :, :]], dim=-3)
        Rm = R[..., torch.as_tensor(self._order, device=R.device), :, :]
        f = self._matrix_to_rep(Rm)  # (..., Jm, d)
        D = self.num_columns
        Y = R.new_zeros(R.shape[:-3] + (D,))
        flat = torch.as_tensor(self._rot_cols.reshape(-1), device=R.device)
        Y = Y.index_copy(-1, flat, f.reshape(f.shape[:-2] + (-1,)))
        Y = Y.index_copy(-1, torch.as_tensor([self.height_column], device=R.device), p[..., 1:2])
        return Y, theta, torch.stack([p[..., 0], p[..., 2]], dim=-1)

    def to_features(self, motion: Motion) -> tuple[np.ndarray, Heading]:
        """``(Y (T, D) float64, Heading)`` of a motion of this layout's skeleton."""
        if not isinstance(motion, Motion):
            raise ValueError(f"to_features needs a Motion, got {type(motion).__name__}")
        sk = self.skeleton
        if not motion.skeleton.same_topology(sk):
            raise ValueError(f"motion {motion.name!r}: its skeleton differs from the layout's ({sk!r})")
        jt = motion.joint_translations
        if jt is not None and not self.ignore_joint_translations:
            mask = sk.translating.copy()
            mask[0] = False
            if mask.any():
                dev = np.abs(jt[:, mask] - sk.offsets[mask]).max(axis=(0, 2))
                if dev.max() > 1e-6:
                    j = np.flatnonzero(mask)[int(np.argmax(dev))]
                    raise ValueError(
                        f"motion {motion.name!r}: joint {sk.names[j]!r} translates by up to {dev.max():.4f} m "
                        "from its offset; joint translations are not features (pass "
                        "ignore_joint_translations=True to drop them)"
                    )
        with torch.no_grad():
            Y, theta, pos = self.encode(torch.tensor(motion.rotations),
                                        torch.tensor(motion.root_translation))
        return Y.numpy(), Heading(theta.numpy(), pos.numpy())

    # ------------------------------------------------------------------ inverse
    def from_features(self, Y: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Local rotations and root translation of features (torch, batched, differentiable).

        Parameters
        ----------
        Y
            ``(..., D)`` features (numpy accepted).

        Returns
        -------
        local_rotations
            ``(..., J, 3, 3)``; the root's relative to the heading.
        root_translation
            ``(..., 3)`` metres: ``(0, height, 0)`` (heading frame).
        """
        Y = rot.as_tensor(Y)
        if Y.ndim < 1 or Y.shape[-1] != self.num_columns:
            raise ValueError(f"features must have shape (..., {self.num_columns}), got {tuple(Y.shape)}")
        dev = Y.device
        f = Y[..., torch.as_tensor(self._rot_cols, device=dev)]  # (..., Jm, d)
        Rm = self._rep_to_matrix(f)
        if self._others.size:
            fixed = self._ref(Y.dtype, dev)[torch.as_tensor(self._others, device=dev)]
            fixed = fixed.expand(Rm.shape[:-3] + fixed.shape)
            Rm = torch.cat([Rm, fixed], dim=-3)
        R = Rm.index_select(-3, torch.as_tensor(self._perm, device=dev))
        h = Y[..., self.height_column]
        z = torch.zeros_like(h)
        return R, torch.stack([z, h, z], dim=-1)

    def restore(self, local_rotations: Any, root_translation: Any, heading: Heading | tuple[Any, Any]):
        """Hand back the removed heading and horizontal position.

        Parameters
        ----------
        local_rotations
            ``(..., T, J, 3, 3)`` as :meth:`from_features` returns (root relative to the heading).
        root_translation
            ``(..., T, 3)`` heading-frame root translation (its x, z are added to the heading's position).
        heading
            A :class:`Heading` of ``T`` frames, or ``(angle (..., T), position (..., T, 2))``.

        Returns
        -------
        local_rotations, root_translation
            World root rotation and position; torch if ``local_rotations`` is torch, else numpy.
        """
        is_t = isinstance(local_rotations, torch.Tensor)
        R = rot.as_tensor(local_rotations)
        p = rot.as_tensor(root_translation, R.dtype).to(R.device)
        if isinstance(heading, Heading):
            angle0, pos0 = heading.angle.copy(), heading.position.copy()
        else:
            angle0, pos0 = heading
        angle = rot.as_tensor(angle0, R.dtype).to(R.device)
        pos = rot.as_tensor(pos0, R.dtype).to(R.device)
        if tuple(angle.shape) != tuple(R.shape[:-3]) or tuple(pos.shape) != tuple(R.shape[:-3]) + (2,):
            raise ValueError(
                f"heading of shape {tuple(angle.shape)} / position {tuple(pos.shape)} does not match rotations "
                f"{tuple(R.shape)}"
            )
        Ry = yaw_matrix(angle)
        root = Ry @ R[..., 0, :, :]
        R = torch.cat([root.unsqueeze(-3), R[..., 1:, :, :]], dim=-3)
        off = (Ry @ torch.stack([p[..., 0], torch.zeros_like(p[..., 1]), p[..., 2]], -1).unsqueeze(-1)).squeeze(-1)
        world = torch.stack([pos[..., 0] + off[..., 0], p[..., 1], pos[..., 1] + off[..., 2]], dim=-1)
        if is_t:
            return R, world
        return R.numpy(), world.numpy()

    # ------------------------------------------------------------------ representations
    def _matrix_to_rep(self, Rm: torch.Tensor) -> torch.Tensor:
        rep = self.representation
        if rep == "sixd":
            return rot.matrix_to_sixd(Rm)
        if rep == "euler":
            out = Rm.new_zeros(Rm.shape[:-2] + (3,))
            for order, idx in self._euler_groups.items():
                i = torch.as_tensor(idx, device=Rm.device)
                out = out.index_copy(-2, i, rot.matrix_to_euler(Rm.index_select(-3, i), order))
            return out
        ref = self._ref(Rm.dtype, Rm.device)[torch.as_tensor(self._order, device=Rm.device)]
        rel = ref.transpose(-1, -2) @ Rm
        if rep == "axis_angle":
            return rot.matrix_to_axis_angle(rel)
        return rot.matrix_to_quaternion(rel)  # w >= 0

    def _rep_to_matrix(self, f: torch.Tensor) -> torch.Tensor:
        rep = self.representation
        if rep == "sixd":
            return rot.sixd_to_matrix(f)
        if rep == "euler":
            parts = []
            idx_all = []
            for order, idx in self._euler_groups.items():
                i = torch.as_tensor(idx, device=f.device)
                parts.append(rot.euler_to_matrix(f.index_select(-2, i), order))
                idx_all.append(idx)
            R = torch.cat(parts, dim=-3)
            inv = np.empty(len(self._order), dtype=np.int64)
            inv[np.concatenate(idx_all)] = np.arange(len(self._order))
            return R.index_select(-3, torch.as_tensor(inv, device=f.device))
        ref = self._ref(f.dtype, f.device)[torch.as_tensor(self._order, device=f.device)]
        if rep == "axis_angle":
            rel = rot.axis_angle_to_matrix(f)
        else:
            rel = rot.quaternion_to_matrix(f / torch.linalg.vector_norm(f, dim=-1, keepdim=True).clamp_min(1e-12))
        return ref @ rel


def _reference(skeleton: Skeleton, reference: Any) -> np.ndarray:
    J = skeleton.num_joints
    if reference is None:
        return np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    if isinstance(reference, Motion):
        reference = [reference]
    if isinstance(reference, (list, tuple)) and reference and all(isinstance(m, Motion) for m in reference):
        rots = []
        for m in reference:
            if not m.skeleton.same_topology(skeleton):
                raise ValueError(f"reference motion {m.name!r} is not of the layout's skeleton")
            R = np.array(m.rotations)
            R[:, 0] = yaw_matrix(-heading_angle(R[:, 0])) @ R[:, 0]
            rots.append(R)
        return mean_rotations(np.concatenate(rots))
    ref = np.asarray(reference, dtype=np.float64)
    if ref.shape != (J, 3, 3):
        raise ValueError(f"reference must be None, motions or rotations of shape ({J}, 3, 3), got {ref.shape}")
    err = np.abs(np.einsum("jki,jkl->jil", ref, ref) - np.eye(3)).max()
    if err > 1e-6 or np.any(np.linalg.det(ref) < 0):
        raise ValueError("reference rotations must be rotation matrices")
    return ref
