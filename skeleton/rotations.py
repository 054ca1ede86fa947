"""Rotation conversions in torch: batched over leading dimensions and differentiable.

Forms
-----
- rotation matrices ``(..., 3, 3)`` acting on column vectors;
- Euler angles ``(..., 3)`` in radians, *intrinsic*, in channel order: ``order="ZXY"`` means
  ``R = Rz(a[..., 0]) @ Rx(a[..., 1]) @ Ry(a[..., 2])`` (BVH's convention). All 12 orders are accepted:
  the 6 Tait-Bryan orders (``"XYZ"`` .. ``"ZYX"``) and the 6 proper Euler orders (``"XYX"``, ``"ZXZ"``, ...).
- unit quaternions ``(..., 4)`` as ``(w, x, y, z)``;
- axis-angle vectors ``(..., 3)``: the axis times the angle in radians;
- the continuous 6-D form ``(..., 6)``: the first two *columns* of ``R`` (Zhou et al., CVPR 2019),
  turned back into a matrix by Gram-Schmidt.

Numpy arrays are accepted and converted (float64); the result is always a torch tensor of the input's
floating dtype. Functions are safe at the singular points: the axis-angle map has a finite gradient at
the identity, the quaternion of a matrix is taken from the best-conditioned of its four formulas, and
Euler angles at gimbal lock put the whole twist on the first angle.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

__all__ = [
    "EULER_ORDERS",
    "TAIT_BRYAN_ORDERS",
    "as_tensor",
    "axis_rotation",
    "euler_to_matrix",
    "matrix_to_euler",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "axis_angle_to_quaternion",
    "quaternion_to_axis_angle",
    "sixd_to_matrix",
    "matrix_to_sixd",
    "rotation_between",
]

TAIT_BRYAN_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
EULER_ORDERS = TAIT_BRYAN_ORDERS + ("XYX", "XZX", "YXY", "YZY", "ZXZ", "ZYZ")
_AXIS = {"X": 0, "Y": 1, "Z": 2}


def as_tensor(x: Any, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``x`` as a floating torch tensor (numpy and lists become float64 unless ``dtype`` is given)."""
    if isinstance(x, torch.Tensor):
        t = x
        if dtype is not None:
            t = t.to(dtype)
        elif not t.is_floating_point():
            t = t.to(torch.float64)
        return t
    arr = np.asarray(x)
    if not arr.flags.writeable:  # e.g. the frozen arrays of a Motion; torch wants writable memory
        arr = arr.copy()
    t = torch.as_tensor(arr)
    if dtype is not None:
        return t.to(dtype)
    if not t.is_floating_point():
        return t.to(torch.float64)
    return t


def _check_last(x: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[x.ndim - len(shape):]) != shape or x.ndim < len(shape):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")


def _check_order(order: str) -> str:
    o = str(order).upper()
    if o not in EULER_ORDERS:
        raise ValueError(f"unknown Euler order {order!r}; expected one of {EULER_ORDERS}")
    return o


def axis_rotation(axis: str, angle: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)``: rotation by ``angle`` (radians, ``(...)``) about the axis ``"X"``, ``"Y"`` or ``"Z"``."""
    angle = as_tensor(angle)
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "X":
        rows = (one, zero, zero, zero, c, -s, zero, s, c)
    elif axis == "Y":
        rows = (c, zero, s, zero, one, zero, -s, zero, c)
    elif axis == "Z":
        rows = (c, -s, zero, s, c, zero, zero, zero, one)
    else:
        raise ValueError(f"axis must be 'X', 'Y' or 'Z', got {axis!r}")
    return torch.stack(rows, dim=-1).reshape(angle.shape + (3, 3))


def euler_to_matrix(angles: Any, order: str = "ZXY") -> torch.Tensor:
    """Rotation matrices from intrinsic Euler angles in channel order.

    Parameters
    ----------
    angles
        ``(..., 3)`` radians; ``angles[..., k]`` is the angle about ``order[k]``.
    order
        One of :data:`EULER_ORDERS`; ``"ZXY"`` gives ``Rz @ Rx @ Ry``.

    Returns
    -------
    torch.Tensor
        ``(..., 3, 3)``.
    """
    order = _check_order(order)
    a = as_tensor(angles)
    _check_last(a, (3,), "angles")
    m0 = axis_rotation(order[0], a[..., 0])
    m1 = axis_rotation(order[1], a[..., 1])
    m2 = axis_rotation(order[2], a[..., 2])
    return m0 @ m1 @ m2


def _safe_atan2(y: torch.Tensor, x: torch.Tensor, bad: torch.Tensor) -> torch.Tensor:
    # atan2 whose gradient stays finite where `bad` (the value there is discarded by the caller)
    return torch.atan2(torch.where(bad, torch.zeros_like(y), y), torch.where(bad, torch.ones_like(x), x))


def matrix_to_euler(matrix: Any, order: str = "ZXY", eps: float = 1e-9) -> torch.Tensor:
    """Intrinsic Euler angles (radians) of rotation matrices, the inverse of :func:`euler_to_matrix`.

    Parameters
    ----------
    matrix
        ``(..., 3, 3)`` rotation matrices.
    order
        One of :data:`EULER_ORDERS`.
    eps
        Below this ``cos`` of the middle angle (Tait-Bryan) or ``sin`` (proper Euler) the matrix is at
        gimbal lock: the third angle is set to 0 and the first angle takes the whole rotation.

    Returns
    -------
    torch.Tensor
        ``(..., 3)`` radians: first and third angles in ``(-pi, pi]``, middle angle in ``[-pi/2, pi/2]``
        (Tait-Bryan) or ``[0, pi]`` (proper Euler).
    """
    order = _check_order(order)
    R = as_tensor(matrix)
    _check_last(R, (3, 3), "matrix")
    i, j, k = (_AXIS[c] for c in order)
    if i != k:  # Tait-Bryan: R = R_i(a) R_j(b) R_k(c)
        s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for the cyclic orders XYZ, YZX, ZXY
        cb = torch.sqrt(R[..., i, i] ** 2 + R[..., i, j] ** 2)
        lock = cb < eps
        b = torch.atan2(s * R[..., i, k], cb)
        a_free = _safe_atan2(-s * R[..., j, k], R[..., k, k], lock)
        c_free = _safe_atan2(-s * R[..., i, j], R[..., i, i], lock)
        a_lock = _safe_atan2(s * R[..., k, j], R[..., j, j], ~lock)
        a = torch.where(lock, a_lock, a_free)
        c = torch.where(lock, torch.zeros_like(c_free), c_free)
    else:  # proper Euler: R = R_i(a) R_j(b) R_i(c), l the third axis
        l = 3 - i - j
        s = 1.0 if (j - i) % 3 == 1 else -1.0
        sb = torch.sqrt(R[..., i, j] ** 2 + R[..., i, l] ** 2)
        lock = sb < eps
        b = torch.atan2(sb, R[..., i, i])
        a_free = _safe_atan2(R[..., j, i], -s * R[..., l, i], lock)
        c_free = _safe_atan2(R[..., i, j], s * R[..., i, l], lock)
        # at lock R = R_i(a +- c): read the angle from the j column of the (j, l) block
        a_lock = _safe_atan2(s * R[..., l, j], R[..., j, j], ~lock)
        a = torch.where(lock, a_lock, a_free)
        c = torch.where(lock, torch.zeros_like(c_free), c_free)
    return torch.stack([a, b, c], dim=-1)


def quaternion_to_matrix(quaternion: Any) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices from quaternions ``(..., 4)`` ``(w, x, y, z)`` (normalised first)."""
    q = as_tensor(quaternion)
    _check_last(q, (4,), "quaternion")
    norm2 = (q * q).sum(-1, keepdim=True)
    if bool((norm2 == 0).any()):
        raise ValueError("quaternion_to_matrix: zero quaternion")
    q = q / torch.sqrt(norm2)
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(matrix: Any) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices ``(..., 3, 3)``.

    Each of the four standard formulas (from ``1 + trace`` and from each diagonal entry) is evaluated and
    the one with the largest denominator is kept, so every branch (including 180-degree rotations) is
    accurate and gradients stay finite.
    """
    R = as_tensor(matrix)
    _check_last(R, (3, 3), "matrix")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * component^2 for w, x, y, z
    sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    best = sq.argmax(dim=-1, keepdim=True)
    # the chosen entry is >= 1 for a rotation matrix; clamping the others keeps their (unused) branches finite
    root = torch.sqrt(torch.clamp(sq, min=0.25))  # = 2 |component|
    cand = torch.stack(
        [
            torch.stack([root[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1) / (2 * root[..., 0:1]),
            torch.stack([m21 - m12, root[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1) / (2 * root[..., 1:2]),
            torch.stack([m02 - m20, m10 + m01, root[..., 2] ** 2, m12 + m21], dim=-1) / (2 * root[..., 2:3]),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, root[..., 3] ** 2], dim=-1) / (2 * root[..., 3:4]),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4)
    q = torch.gather(cand, -2, best.unsqueeze(-1).expand(best.shape[:-1] + (1, 4))).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def axis_angle_to_quaternion(axis_angle: Any) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` of axis-angle vectors ``(..., 3)`` (radians); smooth at zero."""
    v = as_tensor(axis_angle)
    _check_last(v, (3,), "axis_angle")
    t2 = (v * v).sum(-1, keepdim=True)
    small = t2 < 1e-8
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    half = 0.5 * t
    # sin(t/2)/t, with its Taylor series near 0
    k = torch.where(small, 0.5 - t2 / 48.0, torch.sin(half) / t)
    w = torch.where(small, 1 - t2 / 8.0, torch.cos(half))
    return torch.cat([w, k * v], dim=-1)


def quaternion_to_axis_angle(quaternion: Any) -> torch.Tensor:
    """Axis-angle vectors ``(..., 3)`` (angle in ``[0, pi]``) of quaternions ``(..., 4)``; smooth at identity."""
    q = as_tensor(quaternion)
    _check_last(q, (4,), "quaternion")
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    n2 = (v * v).sum(-1, keepdim=True)
    small = n2 < 1e-8
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # angle / sin(angle/2) = 2 atan2(n, w) / n, with its series 2/w (1 - n^2/(3 w^2)) near n = 0 (w ~ 1)
    w_safe = torch.where(small, w, torch.ones_like(w))
    k = torch.where(small, 2.0 / w_safe - 2.0 * n2 / (3.0 * w_safe**3), 2.0 * torch.atan2(n, w) / n)
    return k * v


def axis_angle_to_matrix(axis_angle: Any) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices of axis-angle vectors ``(..., 3)`` (Rodrigues; finite gradient at 0)."""
    v = as_tensor(axis_angle)
    _check_last(v, (3,), "axis_angle")
    t2 = ((v * v) @ v.new_ones(3))[..., None, None]  # |v|^2 (a product: faster than sum(-1) over 3 on CPU)
    small = t2 < 1e-8
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    a = torch.where(small, 1 - t2 / 6.0, torch.sin(t) / t)  # sin t / t
    b = torch.where(small, 0.5 - t2 / 24.0, (1 - torch.cos(t)) / torch.where(small, torch.ones_like(t2), t2))
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(v.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(matrix: Any) -> torch.Tensor:
    """Axis-angle vectors ``(..., 3)`` (angle in ``[0, pi]``) of rotation matrices ``(..., 3, 3)``."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))


def matrix_to_sixd(matrix: Any) -> torch.Tensor:
    """``(..., 6)``: the first two columns of ``R``, concatenated (``R[..., :, 0]`` then ``R[..., :, 1]``)."""
    R = as_tensor(matrix)
    _check_last(R, (3, 3), "matrix")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def sixd_to_matrix(sixd: Any, eps: float = 1e-12) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices from the 6-D form ``(..., 6)`` by Gram-Schmidt.

    The first column is ``a1 / |a1|``; the second is ``a2`` minus its component along the first,
    normalised; the third is their cross product. ``eps`` guards the norms (degenerate input such as
    ``a1 = 0`` or ``a2 || a1`` gives an arbitrary but finite result).
    """
    d = as_tensor(sixd)
    _check_last(d, (6,), "sixd")
    a1, a2 = d[..., :3], d[..., 3:]
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True).clamp(min=eps)
    u = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = u / torch.linalg.vector_norm(u, dim=-1, keepdim=True).clamp(min=eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotation_between(a: Any, b: Any, eps: float = 1e-12) -> torch.Tensor:
    """``(..., 3, 3)``: the smallest rotation taking the direction of ``a`` to that of ``b`` (``(..., 3)``).

    The rotation is about ``a x b`` by the angle between them. Opposite directions (no unique axis) give
    the half turn about an axis perpendicular to ``a``; equal directions give the identity. Lengths do not
    matter (``a`` and ``b`` must be non-zero).
    """
    a = as_tensor(a)
    b = as_tensor(b, dtype=a.dtype)
    _check_last(a, (3,), "a")
    _check_last(b, (3,), "b")
    a, b = torch.broadcast_tensors(a, b)
    a = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    b = b / torch.linalg.vector_norm(b, dim=-1, keepdim=True)
    v = torch.linalg.cross(a, b, dim=-1)
    s = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    # opposite directions: a half turn about a perpendicular axis (a x e, e the axis least along a)
    e = torch.where(a[..., :1].abs() < 0.9, torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype),
                    torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype))
    perp = torch.linalg.cross(a, e, dim=-1)
    perp = perp / torch.linalg.vector_norm(perp, dim=-1, keepdim=True)
    degenerate = s < eps
    axis = torch.where(degenerate, perp, v / torch.where(degenerate, torch.ones_like(s), s))
    angle = torch.where(degenerate, torch.where(c > 0, torch.zeros_like(c), torch.full_like(c, math.pi)),
                        torch.atan2(s, c))
    return axis_angle_to_matrix(axis * angle)
