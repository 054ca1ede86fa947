"""Batched, differentiable forward kinematics.

One Python loop over the joints in topological order; every step is a batched ``(..., 3, 3)`` matmul
over all leading dimensions at once (frames, walkers, ...). Differentiable with respect to the local
rotations, the root translation, the offsets and the joint translations.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, overload

import torch

from .rotations import as_tensor

if TYPE_CHECKING:
    from .skeleton import Skeleton

__all__ = ["forward_kinematics"]


@overload
def forward_kinematics(
    skeleton: Skeleton, local_rotations: Any, root_translation: Any, offsets: Any = ...,
    joint_translations: Any = ..., include_end_sites: bool = ..., return_global_rotations: Literal[False] = ...,
    end_site_offsets: Any = ...,
) -> torch.Tensor: ...


@overload
def forward_kinematics(
    skeleton: Skeleton, local_rotations: Any, root_translation: Any, offsets: Any = ...,
    joint_translations: Any = ..., include_end_sites: bool = ..., *, return_global_rotations: Literal[True],
    end_site_offsets: Any = ...,
) -> tuple[torch.Tensor, torch.Tensor]: ...


def forward_kinematics(
    skeleton: Skeleton,
    local_rotations: Any,
    root_translation: Any,
    offsets: Any = None,
    joint_translations: Any = None,
    include_end_sites: bool = False,
    return_global_rotations: bool = False,
    end_site_offsets: Any = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """World joint positions of a skeleton.

    The root is placed at ``root_translation`` (its offset is **not** added: the MANN convention, see
    :func:`skeleton.read_bvh`); every other joint ``j`` with parent ``p`` is at
    ``P[p] + G[p] @ t[j]`` with ``G[j] = G[p] @ local_rotations[j]``, where ``t[j]`` is its offset, or its
    joint translation when it has position channels and ``joint_translations`` is given.

    Parameters
    ----------
    skeleton
        The skeleton (topology; offsets unless ``offsets`` is given).
    local_rotations
        ``(..., J, 3, 3)`` local rotation matrices.
    root_translation
        ``(..., 3)`` metres, broadcastable against the leading dimensions of ``local_rotations``.
    offsets
        ``None`` (the skeleton's), ``(J, 3)`` or ``(..., J, 3)`` metres (e.g. a shape model's bones).
    joint_translations
        ``None`` or ``(..., J, 3)`` metres: local translations of the non-root joints with position
        channels (``skeleton.translating``), used instead of their offsets; other rows are ignored.
    include_end_sites
        Append the ``E`` end sites after the joints.
    return_global_rotations
        Also return the world rotations ``(..., J, 3, 3)``.
    end_site_offsets
        ``None`` (the skeleton's) or ``(E, 3)`` / ``(..., E, 3)`` metres.

    Returns
    -------
    torch.Tensor or tuple
        Positions ``(..., J[+E], 3)`` in the dtype of ``local_rotations``; with
        ``return_global_rotations`` the tuple ``(positions, global_rotations)``.
    """
    R = as_tensor(local_rotations)
    J = skeleton.num_joints
    if R.ndim < 3 or tuple(R.shape[-3:]) != (J, 3, 3):
        raise ValueError(f"local_rotations must have shape (..., {J}, 3, 3), got {tuple(R.shape)}")
    dtype, device = R.dtype, R.device
    root = as_tensor(root_translation, dtype).to(device)
    if root.ndim < 1 or root.shape[-1] != 3:
        raise ValueError(f"root_translation must have shape (..., 3), got {tuple(root.shape)}")
    batch = torch.broadcast_shapes(R.shape[:-3], root.shape[:-1])
    if offsets is None:
        off = skeleton.as_torch("offsets", dtype, device)
    else:
        off = as_tensor(offsets, dtype).to(device)
        if off.ndim < 2 or tuple(off.shape[-2:]) != (J, 3):
            raise ValueError(f"offsets must have shape (J, 3) or (..., J, 3) with J = {J}, got {tuple(off.shape)}")
        batch = torch.broadcast_shapes(batch, off.shape[:-2])
    jt = None
    mask = skeleton.translating.copy()
    mask[0] = False
    if joint_translations is not None and mask.any():
        jt = as_tensor(joint_translations, dtype).to(device)
        if jt.ndim < 2 or tuple(jt.shape[-2:]) != (J, 3):
            raise ValueError(f"joint_translations must have shape (..., {J}, 3), got {tuple(jt.shape)}")
        batch = torch.broadcast_shapes(batch, jt.shape[:-2])
    R = R.expand(batch + (J, 3, 3))
    parents = skeleton.parents.tolist()
    Rj = R.unbind(-3)  # one backward node for all joints (indexing each joint zero-fills a full gradient)
    glob: list[torch.Tensor] = [Rj[0]]
    pos: list[torch.Tensor] = [root.expand(batch + (3,))]
    for j in range(1, J):
        p = parents[j]
        t = jt[..., j, :] if (jt is not None and mask[j]) else off[..., j, :]
        Gp = glob[p]
        glob.append(Gp @ Rj[j])
        pos.append(pos[p] + (Gp @ t.unsqueeze(-1)).squeeze(-1))
    P = torch.stack(pos, dim=-2)
    G = torch.stack(glob, dim=-3) if include_end_sites or return_global_rotations else None
    if G is not None and include_end_sites and skeleton.num_end_sites:
        esp = skeleton.as_torch("end_site_parents", torch.int64, device)
        if end_site_offsets is None:
            eo = skeleton.as_torch("end_site_offsets", dtype, device)
        else:
            eo = as_tensor(end_site_offsets, dtype).to(device)
            E = skeleton.num_end_sites
            if eo.ndim < 2 or tuple(eo.shape[-2:]) != (E, 3):
                raise ValueError(f"end_site_offsets must have shape (..., {E}, 3), got {tuple(eo.shape)}")
        Ge = G.index_select(-3, esp)
        Pe = P.index_select(-2, esp) + (Ge @ eo.unsqueeze(-1)).squeeze(-1)
        P = torch.cat([P, Pe], dim=-2)
    if G is not None and return_global_rotations:
        return P, G
    return P
