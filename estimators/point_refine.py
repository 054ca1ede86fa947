"""A pose fitted to target points through the skeleton: Gauss-Newton on the joints' rotations.

The footage path (:data:`estimators.temporal_filter.FOOTAGE_OPTIONS`) answers each frame by a network: the dog
encoder regresses the latents from noisy points, and the completion network predicts every point of a frame
from the frames within +-1 s. The latter's points are closer to the truth on the points that are seen
(bench/RESULTS.md, "estimators: the dog encoder", session 12) but are a point cloud, not a pose. This module
moves a pose (the encoder's) onto such targets under the skeleton's constraints (bone lengths, the tree of
joints): per frame, the local rotations ``R_j <- R_j exp([phi_j])`` and the root's position minimise::

    0.5 sum_p w_p |(x_p - y_p) / sigma|^2 + 0.5 sum_j |Phi_j|^2 / prior^2

with ``x_p`` the pose's points (forward kinematics), ``y_p`` the targets, ``Phi_j`` the accumulated rotation of
joint ``j`` away from the start (a Gaussian prior of ``prior`` radians per axis that keeps joints the targets
do not determine, e.g. a joint's twist, where the start had them). A point moves with joint ``j``'s increment
by ``-[x_p - x_j]_x G_j phi_j`` (``G_j`` the joint's global rotation), so the Jacobian is analytic and a
frame's normal equations have ``3 J + 3`` unknowns: a batched Cholesky per step. A step is kept per frame
only where it lowers that frame's objective. No GP and no network here: generic for any skeleton.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from skeleton import forward_kinematics
from skeleton.rotations import axis_angle_to_matrix

__all__ = ["refine_to_points", "moved_points"]


def moved_points(parents: np.ndarray, end_site_parents: np.ndarray, num_points: int) -> torch.Tensor:
    """``(J, P)`` bool: point ``p`` (the joints, then the end sites; the first ``num_points``) moves with the
    rotation of joint ``j`` (``j`` is a strict ancestor of the point, or the end site's parent)."""
    parents = np.asarray(parents)
    J = parents.shape[0]
    anc = np.zeros((J, J), dtype=bool)  # anc[i, j]: j is a strict ancestor of i
    for i in range(1, J):
        anc[i] = anc[parents[i]]
        anc[i, parents[i]] = True
    esp = np.asarray(end_site_parents, dtype=np.int64)
    sites = anc[esp] | (np.arange(J)[None, :] == esp[:, None])
    return torch.as_tensor(np.concatenate([anc.T, sites.T], axis=1)[:, :num_points])


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1), torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def refine_to_points(skeleton, local_rotations: torch.Tensor, root: torch.Tensor, targets: torch.Tensor,
                     weights: torch.Tensor, *, sigma: float | torch.Tensor = 0.015, prior: float = 0.2,
                     iters: int = 3, offsets: torch.Tensor | None = None,
                     end_site_offsets: torch.Tensor | None = None, free: torch.Tensor | None = None,
                     return_points: bool = False) -> tuple[torch.Tensor, ...]:
    """Fit the pose ``(local_rotations (T, J, 3, 3), root (T, 3))`` (the root's rotation in the targets'
    frame) to ``targets`` (T, P, 3) with ``weights`` (T, P) >= 0 (module docstring).

    Parameters
    ----------
    skeleton
        The :class:`~skeleton.Skeleton`; ``P`` is its joints or its joints and end sites.
    sigma
        The targets' scale in metres (scalar or per axis (3,)).
    prior
        Standard deviation (radians) of each joint's rotation away from the start; ``inf``: none.
    iters
        Gauss-Newton steps.
    offsets, end_site_offsets
        Bone lengths (default the skeleton's).
    free
        ``(J,)`` bool: the joints that may rotate (default all).
    return_points
        Also return the refined pose's points (T, P, 3).

    Returns
    -------
    The refined local rotations and root positions; frames without a positive weight are the start.
    """
    T, J = local_rotations.shape[:2]
    P = targets.shape[1]
    if targets.shape != (T, P, 3) or weights.shape != (T, P) or root.shape != (T, 3):
        raise ValueError(f"refine_to_points: targets {tuple(targets.shape)}, weights {tuple(weights.shape)}, "
                         f"root {tuple(root.shape)} do not match {T} frames of {J} joints")
    if not (prior > 0) or iters < 0:
        raise ValueError(f"refine_to_points: prior must be > 0 and iters >= 0, got {prior!r}, {iters!r}")
    dtype = local_rotations.dtype
    sites = P > skeleton.num_joints
    off = torch.as_tensor(np.array(skeleton.offsets), dtype=dtype) if offsets is None else offsets
    soff = (torch.as_tensor(np.array(skeleton.end_site_offsets), dtype=dtype) if end_site_offsets is None
            else end_site_offsets) if sites else None
    free_j = torch.ones(J, dtype=torch.bool) if free is None else torch.as_tensor(free, dtype=torch.bool)
    pj, pp = (moved_points(skeleton.parents, skeleton.end_site_parents, P) & free_j[:, None]).nonzero(as_tuple=True)
    sig = torch.as_tensor(sigma, dtype=dtype).expand(3)
    w = torch.where(torch.isfinite(targets).all(-1), weights.to(dtype).clamp_min(0), torch.zeros((), dtype=dtype))
    w3 = (w[..., None] / sig**2).reshape(T, 3 * P)  # per residual coordinate
    y = torch.nan_to_num(targets.to(dtype))
    inv_p2 = 0.0 if math.isinf(prior) else 1.0 / prior**2
    n = 3 * J + 3

    def points(Rl: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return forward_kinematics(skeleton, Rl, r, offsets=off, include_end_sites=sites, end_site_offsets=soff,
                                  return_global_rotations=True)

    def objective(x: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        d = (x[:, :P] - y).reshape(T, 3 * P)
        return 0.5 * (w3 * d * d).sum(-1) + 0.5 * inv_p2 * (phi * phi).sum((1, 2))

    Rl, r = local_rotations.clone(), root.clone()
    phi = torch.zeros(T, J, 3, dtype=dtype)  # the accumulated increments (the prior's argument)
    x, G = points(Rl, r)
    f = objective(x, phi)
    lin = torch.float32  # the normal equations in float32 (faster; the true objective arbitrates every step)
    reg = torch.full((n,), inv_p2, dtype=lin)
    reg[3 * J:] = 0.0
    # the Jacobian (T, P, 3, J + 1, 3): d x_p / d phi_j (only where p moves with j), then the root's position
    Jac = torch.zeros(T, P, 3, J + 1, 3, dtype=lin)
    Jac[:, :, :, J] = torch.eye(3, dtype=lin)
    Jf = Jac.view(T, 3 * P, n)
    w3l = w3.to(lin)[..., None]
    for _ in range(iters):
        # a point moves with joint j's increment by -[x_p - x_j]_x G_j phi_j
        Jac[:, pp, :, pj] = (-_skew(x[:, pp] - x[:, pj]) @ G[:, pj]).to(lin).transpose(0, 1)
        WJ = w3l * Jf
        H = Jf.mT @ WJ
        g = (WJ.mT @ (x[:, :P] - y).reshape(T, 3 * P, 1).to(lin))[..., 0]
        g[:, :3 * J] += inv_p2 * phi.reshape(T, 3 * J).to(lin)
        dH = H.diagonal(dim1=1, dim2=2)
        dH.mul_(1.0 + 1e-5).add_(reg + 1e-9)
        L, info = torch.linalg.cholesky_ex(H)
        d = -torch.cholesky_solve(g[..., None], L)[..., 0].to(dtype)
        d = torch.where((info == 0)[:, None], d, torch.zeros((), dtype=dtype))
        dphi = d[:, :3 * J].reshape(T, J, 3)
        Rl1 = Rl @ axis_angle_to_matrix(dphi)
        r1 = r + d[:, 3 * J:]
        x1, G1 = points(Rl1, r1)
        f1 = objective(x1, phi + dphi)
        ok = (f1 < f) & torch.isfinite(f1)
        Rl = torch.where(ok[:, None, None, None], Rl1, Rl)
        r = torch.where(ok[:, None], r1, r)
        x = torch.where(ok[:, None, None], x1, x)
        G = torch.where(ok[:, None, None, None], G1, G)
        phi = torch.where(ok[:, None, None], phi + dphi, phi)
        f = torch.where(ok, f1, f)
    return (Rl, r, x[:, :P]) if return_points else (Rl, r)


#: Standard deviation (radians) of a joint's rotation away from the encoder's in ``FitOptions.point_refine``;
#: the weight of a hidden point's target (the completion network's) against a seen point's (the points
#: network's); the targets' scale (m). Chosen on the held-out windows of the 8 training clips a model was
#: trained without (bench/RESULTS.md, "estimators: the dog encoder", session 12; 3 seeds: prior 0.2 against
#: 0.05 and 0.5, hidden weight 0.3 against 0.1 and 1).
POINT_PRIOR = 0.2
HIDDEN_WEIGHT = 0.3
TARGET_SIGMA = 0.015


def point_targets(model, X: np.ndarray, C: np.ndarray | None, opt, completed: np.ndarray | None = None,
                  cache: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The targets (T, P, 3) and weights (T, P) of ``FitOptions.point_refine`` for a clip's input ``X`` (after
    ``input_median``, before ``completion``) with confidences ``C``: the seen points (positive fitting weight)
    from the model's points network at weight 1, the others from its completion network (when the file has
    one) at :data:`HIDDEN_WEIGHT`, each point filtered over the frames by ``opt.temporal_filter``; weight 0
    where a frame has too few seen points for the networks' alignment. ``completed``: the input with the
    completion network's points already filled in (``FitOptions.completion``), reused for the others; ``cache``:
    its alignments of the frames (:meth:`estimators.completion.Completion.predict`), reused too."""
    from .alignment import up_rotation
    from .completion import completion, points_network
    from .temporal_filter import filter_over_time
    from .weights import fitting_weights

    net = points_network(model)
    if net is None:
        raise ValueError("FitOptions.point_refine needs a model file with a points network: add one with "
                         "`hgplvm train-encoder MODEL --points --clips TRAIN`")
    C = np.ones(X.shape[:2]) if C is None else np.asarray(C, dtype=np.float64)
    u = torch.as_tensor(np.asarray(opt.up, dtype=np.float64))
    u = u / u.norm()
    sig = torch.as_tensor(np.broadcast_to(np.asarray(opt.sigma, dtype=np.float64), (3,)).copy())
    a = torch.as_tensor(np.nan_to_num(X))
    W = torch.as_tensor(fitting_weights(X, model.skeleton, C))
    seen = W > 0
    y, ok = net.predict(a, W, u, up_rotation(u), sig, opt.loss, opt.loss_scale, cache=cache)
    w = torch.where(seen, torch.ones((), dtype=y.dtype), torch.zeros((), dtype=y.dtype))
    comp = completion(model)
    if completed is not None:  # the completion network's points where it filled them
        filled = torch.as_tensor(np.isfinite(completed).all(-1)) & ~seen
        y = torch.where(filled[..., None], torch.as_tensor(np.nan_to_num(completed)), y)
        w = torch.where(filled, torch.full((), HIDDEN_WEIGHT, dtype=w.dtype), w)
    elif comp is not None and bool((~seen).any()):
        yc, okc = comp.predict(a, W, u, up_rotation(u), sig, opt.loss, opt.loss_scale)
        y = torch.where(seen[..., None], y, yc)
        w = torch.where(seen, w, HIDDEN_WEIGHT * okc[:, None].to(w.dtype))
    w = w * ok[:, None].to(w.dtype)
    T = X.shape[0]
    frames = torch.as_tensor(np.flatnonzero(ok.numpy()))
    if opt.temporal_filter > 0 and frames.numel() > 1:
        y[frames] = filter_over_time(y[frames], frames, T, float(opt.temporal_filter))
    return y, w


def refine_fit(model, res, X: np.ndarray, C: np.ndarray | None, opt, completed: np.ndarray | None = None,
               cache: dict | None = None):
    """``FitOptions.point_refine`` on a per-frame :class:`~estimators.fitting.FitResult` ``res`` of the input
    ``X``, ``C`` (after ``input_median``, before ``completion``; ``completed``: after it): its pose (``joints``, ``local_rotations``,
    ``root_translation``) moved onto :func:`point_targets` by ``opt.point_refine`` Gauss-Newton steps of
    :func:`refine_to_points`; ``map_joints``, ``features``, ``latents`` and the rigid transform stay the fit's.
    Flagged frames keep their pose."""
    from dataclasses import replace

    y, w = point_targets(model, X, C, opt, completed, cache)
    w[torch.as_tensor(res.flagged)] = 0.0
    sk = res.skeleton
    Rl, root, cam = refine_to_points(sk, torch.as_tensor(res.local_rotations), torch.as_tensor(res.root_translation),
                                     y, w, sigma=TARGET_SIGMA, prior=POINT_PRIOR, iters=int(opt.point_refine),
                                     return_points=True)
    if not torch.isfinite(cam).all():
        raise RuntimeError("internal error: the point refinement produced non-finite joints")
    return replace(res, joints=cam.numpy(), local_rotations=Rl.numpy(), root_translation=root.numpy())
