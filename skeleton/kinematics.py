"""Batched, differentiable forward kinematics.

One Python loop over the depths of the tree; every step is one batched ``(..., n, 3, 3)`` matmul of the
``n`` joints of that depth over all leading dimensions at once (frames, walkers, ...): the dog skeleton's
21 joints in 6 steps instead of 20 (bench/RESULTS.md "estimators: the dog encoder", session 14). Differentiable with respect to the local
rotations, the root translation, the offsets and the joint translations.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, overload

import torch

from .rotations import as_tensor

if TYPE_CHECKING:
    from .skeleton import Skeleton

__all__ = ["forward_kinematics"]


def _level_plan(skeleton: Skeleton, device: Any) -> tuple[torch.Tensor, list[int], list[torch.Tensor | None],
                                                           torch.Tensor]:
    """The joints grouped by depth, once per skeleton (its tensor cache): ``order`` (J,) the joints level by
    level (parents before children), ``sizes`` the joints per level, ``parent_pos[k]`` (n_k,) each level-k
    joint's parent's position within level k - 1 (None where that is the identity), ``inverse`` (J,) the
    position of every joint in ``order``."""
    cache = skeleton._tensor_cache  # type: ignore[attr-defined]
    key = ("levels", str(device))
    if key not in cache:
        parents = [int(p) for p in skeleton.parents]
        depth = [0] * len(parents)
        for j in range(1, len(parents)):
            depth[j] = depth[parents[j]] + 1
        levels = [[j for j in range(len(parents)) if depth[j] == d] for d in range(max(depth) + 1)]
        order = [j for lev in levels for j in lev]
        where = {j: i for lev in levels for i, j in enumerate(lev)}
        ppos: list[torch.Tensor | None] = [None]
        for k in range(1, len(levels)):
            pp = [where[parents[j]] for j in levels[k]]
            ppos.append(None if pp == list(range(len(levels[k - 1]))) else torch.tensor(pp, device=device))
        inverse = torch.empty(len(order), dtype=torch.int64)
        inverse[torch.tensor(order)] = torch.arange(len(order))
        cache[key] = (torch.tensor(order, device=device), [len(lev) for lev in levels], ppos, inverse.to(device))
    return cache[key]


def _by_level(skeleton: Skeleton, R: torch.Tensor, root: torch.Tensor, off: torch.Tensor, rotations: bool,
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Positions (..., J, 3) and, with ``rotations``, world rotations (..., J, 3, 3) of local rotations ``R``
    (..., J, 3, 3), root positions (..., 3) and joint offsets ``off`` ((..., )J, 3): one depth of the tree
    at a time (:func:`_level_plan`)."""
    order, sizes, parent_pos, inverse = _level_plan(skeleton, R.device)
    Rl = R.index_select(-3, order).split(sizes, dim=-3)  # one backward node for all joints
    Tl = off.index_select(-2, order).split(sizes, dim=-2)
    glob: list[torch.Tensor] = [Rl[0]]
    pos: list[torch.Tensor] = [root[..., None, :]]
    for k in range(1, len(sizes)):
        Gp, Pp = glob[-1], pos[-1]
        idx = parent_pos[k]
        if idx is not None:
            Gp, Pp = Gp.index_select(-3, idx), Pp.index_select(-2, idx)
        glob.append(Gp @ Rl[k])
        pos.append(Pp + (Gp @ Tl[k].unsqueeze(-1)).squeeze(-1))
    P = torch.cat(pos, dim=-2).index_select(-2, inverse)
    return P, (torch.cat(glob, dim=-3).index_select(-3, inverse) if rotations else None)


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
    if jt is not None:
        off = torch.where(torch.as_tensor(mask, device=device)[:, None], jt, off)
    P, G = _by_level(skeleton, R, root.expand(batch + (3,)), off, include_end_sites or return_global_rotations)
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
