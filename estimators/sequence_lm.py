"""A Levenberg-Marquardt solver for one window of the whole-clip fit (``SequenceOptions(solver="lm")``).

The window objective of :mod:`estimators.sequence` is a sum of squares up to the robust loss's weights (IRLS)
and the tree prior's fixed variances: per frame the data residuals ``sqrt(W_j w_irls) (c_j - y_j) / sigma``
(``c`` the camera-space points), the tree prior's residuals (root latent, every child's latent minus its
parent's GP mean over the parent's fixed predictive standard deviation, the feature residual over its
prior standard deviation) and the hidden-leaf penalty's; over time the velocity and acceleration of the
points and the second differences of the translation and rotation. Those couple frames ``k`` and
``k +- 1, k +- 2`` only, so the Gauss-Newton normal equations ``H d = -g`` are block-banded (blocks of
the variables of a frame, two blocks either side of the diagonal): a damped step costs one band Cholesky
(:func:`block_banded_solve`), ``O(T m^3)``. The feature residual (a value per feature column) enters the
points only through each joint's rotation rate (3 directions of a 6D rotation's 6 columns) and the height;
in its other directions the objective is its isotropic prior alone (unless the hidden-leaf penalty sees
them), solved in closed form, so a frame's block has ``m`` = latents + 3 per joint + 1 + 4 variables
instead of latents + columns + 4.

The Jacobians of a frame's quantities with respect to its own variables are analytic: the RBF GP means'
(:class:`estimators.decoding.GPMean`'s factors), forward kinematics' (a point moves with joint ``j``'s local
rotation by ``G_parent dR_j G_j^T (p - p_j)``; ``dR_j`` from the feature layout by forward-mode AD over
the columns of a joint, all joints at once), the yaw's and the translation's. The model is generic: any
tree H-GPLVM (``free="all"`` or ``"root"``) and any skeleton and feature layout.

The window's tree prior (``missing="marginal"``: root, parent-child terms, feature residual) is exactly
quadratic in these residuals; the Huber loss enters through its IRLS weights and the GP means in their
float32 products, and the true objective arbitrates every difference.

Honest LM: a step is taken only when the true window objective (the one L-BFGS minimises, given by the
caller) decreases; the damping follows the ratio of actual to predicted decrease (Nielsen's rule); the IRLS
weights are recomputed at every linearisation; the solver stops after ``iters`` linearisations or when the
relative decrease falls below ``tol``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from skeleton import forward_kinematics
from skeleton.rotations import axis_angle_to_matrix

from .robust import irls_weight

__all__ = ["WindowTerms", "block_banded_solve", "linearise", "lm_supported", "lm_window"]


@dataclass
class WindowTerms:
    """The terms of one window's objective (what :func:`estimators.sequence._fit_window` builds).

    ``prob``: the window's :class:`~estimators.fit_problem.StageProblem` (packing, units); ``frames`` (T,)
    the window's frames in the fitter's clip; ``smooth``: the velocity weight; ``joint_accel`` (m / s^2, 0:
    none), ``accel`` (m / frame^2), ``rot_accel`` (per frame^2): the temporal scales; ``dt`` (s) the frame
    step; ``hidden``: the hidden-leaf penalty (:meth:`estimators.temporal_prior.HiddenLeafPrior.penalty`'s
    function, with its ``residuals``) or None; ``vel_factor`` (T-1, P), ``acc_factor`` (T-2, P): per-term
    factors of the points' velocity and acceleration terms (:func:`estimators.sequence.unseen_factors`)
    or None (all 1).
    """

    prob: Any
    frames: torch.Tensor
    smooth: float
    joint_accel: float
    accel: float
    rot_accel: float
    dt: float
    hidden: Any = None
    vel_factor: torch.Tensor | None = None
    acc_factor: torch.Tensor | None = None


def lm_supported(decoder: Any) -> bool:
    """Whether the solver handles ``decoder``: a tree H-GPLVM (:class:`~estimators.decoding.TreeDecoder`)
    whose nodes all have RBF kernels (the analytic GP mean Jacobian)."""
    from .decoding import TreeDecoder

    return isinstance(decoder, TreeDecoder) and all(getattr(decoder.means[n], "fast", False) for n in decoder.order)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices of (..., 3) vectors."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1), torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _gp_mean_jacobian(mean: Any, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (B, d) and its Jacobian (B, d, q) of an RBF :class:`~estimators.decoding.GPMean` at ``x`` (B, q):
    ``dm / dx_j = ((K * Xs_j) A - xs_j m) / l_j``."""
    if not getattr(mean, "fast", False):
        raise ValueError("solver='lm' needs RBF kernels on every node of the tree (the analytic GP mean Jacobian)")
    xs = x.to(mean.dtype) * mean.inv_ls
    q = xs.shape[1]
    xa = torch.cat([xs, -0.5 * (xs * xs).sum(-1, keepdim=True), torch.ones_like(xs[:, :1])], 1)
    K = torch.mm(xa, mean.Xa2T).exp2_()  # (B, n)
    m = K @ mean.A
    KX = K[:, None, :] * mean.XaT[None, :q, :]  # (B, q, n)
    Jt = (KX @ mean.A - xs[:, :, None] * m[:, None, :]) * mean.inv_ls[None, :, None]  # (B, q, d)
    return m.to(x.dtype), Jt.transpose(1, 2).to(x.dtype)


class _Kinematics:
    """Points (B, P, 3) of feature rows and their Jacobian (B, P, 3, D) (see the module docstring)."""

    def __init__(self, fitter: Any) -> None:
        body = fitter.body
        self.body, self.layout, self.sk = body, body.layout, body.sk
        D = self.layout.num_columns
        self.P = fitter.w.shape[1]
        names = list(self.sk.names)
        cols = [(names.index(n), a, b) for n, (a, b) in self.layout.joint_columns.items()]
        width = max((b - a for _, a, b in cols), default=0)
        J = self.sk.num_joints
        self.col = torch.full((J, width), -1, dtype=torch.int64)  # (J, K) feature column of joint j's k-th value
        for j, a, b in cols:
            self.col[j, :b - a] = torch.arange(a, b)
        self.tangents = torch.zeros(width, D, dtype=fitter.dtype)
        for k in range(width):
            c = self.col[:, k]
            self.tangents[k, c[c >= 0]] = 1.0
        dep = fitter.column_points()  # (D, P): the points each column moves
        self.mask = torch.zeros(J, width, self.P, dtype=fitter.dtype)
        ok = self.col >= 0
        self.mask[ok] = dep[self.col[ok]].to(fitter.dtype)
        self.parents = torch.tensor(np.array(self.sk.parents), dtype=torch.int64)
        self.h = int(self.layout.height_column)
        self.D = D

    def __call__(self, F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, J = F.shape[0], self.sk.num_joints
        fn = self.layout.from_features
        dRs = []
        for k in range(self.tangents.shape[0]):  # every joint's k-th column at once (joints do not interact)
            res = torch.func.jvp(fn, (F,), (self.tangents[k].expand(B, -1).to(F.dtype),))
            R, root = res[0]
            dRs.append(res[1][0])
        body = self.body
        pts, G = forward_kinematics(self.sk, R, root, offsets=body.offsets, include_end_sites=body.sites,
                                    end_site_offsets=body.site_offsets if body.sites else None,
                                    return_global_rotations=True)
        pts = pts[:, :self.P]
        eye = torch.eye(3, dtype=F.dtype).expand(B, 1, 3, 3)
        Gp = torch.cat([eye, G], 1)[:, self.parents.clamp_min(-1) + 1]  # (B, J, 3, 3); the root's parent: I
        dR = torch.stack(dRs, 2)  # (B, J, K, 3, 3)
        M = Gp[:, :, None] @ dR @ G[:, :, None].transpose(-1, -2)  # (B, J, K, 3, 3)
        diff = pts[:, None] - pts[:, :J][:, :, None]  # (B, J, P, 3): p - p_j
        dp = torch.einsum("bjkxy,bjpy->bjkpx", M, diff) * self.mask[None, :, :, :, None].to(F.dtype)
        out = F.new_zeros(B, self.D, self.P, 3)
        ok = self.col >= 0
        out[:, self.col[ok]] = dp[:, ok]
        if self.h >= 0:  # the root's height moves every point along the layout's up axis
            t = torch.zeros(B, self.D, dtype=F.dtype)
            t[:, self.h] = 1.0
            res = torch.func.jvp(fn, (F,), (t,))
            out[:, self.h] = res[1][1][:, None, :]
        A = dR @ R[:, :, None].transpose(-1, -2)  # skew: dR_jk R_j^T = [w_jk]x
        self.omega = 0.5 * torch.stack([A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0],
                                        A[..., 1, 0] - A[..., 0, 1]], -1)  # (B, J, K, 3)
        return pts, out.permute(0, 2, 3, 1)  # (B, P, 3), (B, P, 3, D)

    def residual_basis(self, de: torch.Tensor, full: torch.Tensor) -> torch.Tensor:
        """An orthonormal basis (B, D, r) of the feature residual's directions that move a point, after a
        call: per joint the span of its columns' rotation rates ``w_jk de_jk`` (3 of a 6D rotation's 6),
        the height column, every column of no joint; all directions of the joints with a column in ``full``
        (D,) bool (those the hidden-leaf penalty sees). ``de`` (D,): d features / d residual variable."""
        om = self.omega
        B, J, K, _ = om.shape
        ok = self.col >= 0
        cols_all = torch.zeros(self.D, dtype=torch.bool)
        cols_all[self.col[ok]] = True
        blocks, total = [], 0
        for j in range(J):
            c = self.col[j][self.col[j] >= 0]
            if c.numel() == 0:
                continue
            if bool(full[c].any()) or c.numel() <= 3:
                Q = torch.eye(c.numel(), dtype=om.dtype).expand(B, -1, -1)
            else:
                W = om[:, j, :c.numel()] * de[c].to(om.dtype)[None, :, None]  # (B, w, 3)
                Q = torch.linalg.qr(W).Q  # (B, w, 3)
            blocks.append((c, Q, total))
            total += Q.shape[2]
        rest = (~cols_all).nonzero()[:, 0]  # the height and any column of no joint: its own axis
        V = om.new_zeros(B, self.D, total + rest.numel())
        for c, Q, o in blocks:
            V[:, c, o:o + Q.shape[2]] = Q
        V[:, rest, total + torch.arange(rest.numel())] = 1.0
        return V


@dataclass
class Linearisation:
    """Gauss-Newton blocks of a window in the reduced variables of every frame (its latents, a basis ``V``
    of the feature residual's directions that the points and the hidden-leaf penalty see, its rotation and
    translation): ``H0`` (T, m, m) diagonal blocks, ``H1`` (T-1, m, m) blocks ``(k, k+1)``, ``H2`` (T-2, m,
    m) blocks ``(k, k+2)``, the gradient ``g`` (T, m); in the residual's other directions the objective is
    its isotropic prior alone (curvature ``h_null``, gradient ``g_null`` (T, D)), solved in closed form;
    ``f`` the model's objective at the linearisation point (IRLS-weighted sum of squares)."""

    H0: torch.Tensor
    H1: torch.Tensor
    H2: torch.Tensor
    g: torch.Tensor
    f: float
    nlat: int
    V: torch.Tensor | None = None
    g_null: torch.Tensor | None = None
    h_null: float = 0.0

    def step(self, lam: float) -> tuple[torch.Tensor, float]:
        """The damped step (T, n) in the full variables of :class:`~estimators.fit_problem.StageProblem` and
        the decrease the Gauss-Newton model predicts for it (``(H + lam I) d = -g``)."""
        diag = torch.diagonal(self.H0, dim1=1, dim2=2)
        H0 = self.H0 + torch.diag_embed(torch.full_like(diag, lam) + 1e-9 * diag)
        try:  # the factor in float32 with a refinement step (faster); float64 where float32 fails
            d = block_banded_solve(H0, self.H1, self.H2, -self.g, torch.float32)
        except np.linalg.LinAlgError:
            d = block_banded_solve(H0, self.H1, self.H2, -self.g)
        pred = 0.5 * float(lam * (d * d).sum() - (self.g * d).sum())  # -(g.d + d.H d / 2) at (H + lam) d = -g
        if self.V is None or self.g_null is None:
            return d, pred
        r = self.V.shape[2]
        gam = -self.g_null / (self.h_null + lam)
        pred += float(-(self.g_null * gam).sum() - 0.5 * self.h_null * (gam * gam).sum())
        e = (self.V @ d[:, self.nlat:self.nlat + r, None])[..., 0] + gam
        return torch.cat([d[:, :self.nlat], e, d[:, self.nlat + r:]], 1), pred


def _temporal_weights(T: int, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Banded precision over time per channel of ``sum a (c_{k+1} - c_k)^2 + b (c_{k+1} - 2 c_k + c_{k-1})^2``
    (twice the objective's halves; ``a`` (C,) or per term (T-1, C), ``b`` (C,) or (T-2, C)): diagonal
    (T, C), first (T-1, C) and second (T-2, C) off-diagonals."""
    C = a.shape[-1]
    q0 = a.new_zeros(T, C)
    q1 = a.new_zeros(max(T - 1, 0), C)
    q2 = a.new_zeros(max(T - 2, 0), C)
    if T >= 2:
        q0[:-1] += a
        q0[1:] += a
        q1 -= a
    if T >= 3:
        for s, c in enumerate((1.0, -2.0, 1.0)):
            q0[s:T - 2 + s] += c * c * b
        q1[:-1] += -2.0 * b
        q1[1:] += -2.0 * b
        q2 += b
    return q0, q1, q2


def _band_apply(q: tuple[torch.Tensor, ...], c: torch.Tensor) -> torch.Tensor:
    """``Q c`` for the banded per-channel precision ``q`` (:func:`_temporal_weights`) and ``c`` (T, C)."""
    q0, q1, q2 = q
    out = q0 * c
    if c.shape[0] >= 2:
        out[:-1] += q1 * c[1:]
        out[1:] += q1 * c[:-1]
    if c.shape[0] >= 3:
        out[:-2] += q2 * c[2:]
        out[2:] += q2 * c[:-2]
    return out


def _latents(terms: WindowTerms, z: dict[str, torch.Tensor], nlat: int):
    """Every node's latent (T, q), its Jacobian (T, q, nlat) in the optimiser's units, and each internal
    node's GP mean of its children (T, sum q) with its Jacobian (T, sum q, q)."""
    prob = terms.prob
    dec, dtype = prob.decoder, prob.f.dtype
    T = next(iter(z.values())).shape[0]
    lat = dec.all_latents(z)
    dlat, o = {}, 0
    for k, q in prob.dims.items():
        if k != "residual":
            J = torch.zeros(T, q, nlat, dtype=dtype)
            J[:, range(q), range(o, o + q)] = prob.zs[k].to(dtype)
            dlat[k] = J
        o += q
    means, Jm = {}, {}
    spec = dec.model.spec
    for n in dec.order:  # top-down: a node's Jacobian before its children's
        if not spec[n].children:
            continue
        m, Jn = _gp_mean_jacobian(dec.means[n], lat[n].to(dtype))
        means[n], Jm[n] = m, Jn
        s = 0
        for c in spec[n].children:
            qc = dec.model.node(c).latent_dim
            if c not in dlat:  # not free: follows its parent's mean
                dlat[c] = Jn[:, s:s + qc] @ dlat[n]
            s += qc
    return lat, dlat, means, Jm


def _prior_residuals(terms: WindowTerms, z: dict, lat: dict, dlat: dict, means: dict, Jm: dict):
    """The tree prior's residuals (T, k) and their Jacobian (T, k, nlat) (``0.5 |r|^2`` per frame, before
    ``prior_weight``): the root's latent, every child's latent minus its parent's mean over the parent's
    fixed predictive standard deviation (``free="all"``); None when there are none."""
    dec = terms.prob.decoder
    spec, dtype = dec.model.spec, terms.prob.f.dtype
    rp, Jp = [], []
    if spec.root_prior != "none":
        rp.append(lat[dec.root])
        Jp.append(dlat[dec.root])
    if dec.free == "all":
        for n in dec.internal:
            sd = dec._variance(n, z[n]).to(dtype).sqrt()[:, None]
            s0 = 0
            for c in spec[n].children:
                qc = dec.model.node(c).latent_dim
                rp.append((lat[c] - means[n][:, s0:s0 + qc]) / sd)
                Jp.append((dlat[c] - Jm[n][:, s0:s0 + qc] @ dlat[n]) / sd[..., None])
                s0 += qc
    return (torch.cat(rp, 1), torch.cat(Jp, 1)) if rp else None


def _channel_jacobian(terms: WindowTerms, cam: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                      dcam_x: torch.Tensor, r0: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The channels with a temporal weight, points (3P), rotation (9), translation (3): values (T, C) and
    Jacobian (T, C, m); ``dcam_x`` (T, 3P, m) the points' Jacobian in the latents and the residual's basis,
    ``r0`` the first transform column (the rotation increment about the up axis, or 3 axes, at zero)."""
    prob, f = terms.prob, terms.prob.f
    T, P, _ = cam.shape
    m, dtype = dcam_x.shape[2], cam.dtype
    dcam = dcam_x.reshape(T, P, 3, m)
    axes = f.u.to(dtype)[None] if prob.nrot == 1 else torch.eye(3, dtype=dtype)
    rel = cam - t[:, None, :]
    dRm = torch.zeros(T, 9, m, dtype=dtype)
    for k in range(prob.nrot):  # d c = r_scale axes[k] x (c - t), d R = r_scale [axes[k]]x R
        dcam[..., r0 + k] = f.r_scale * torch.cross(axes[k].expand_as(rel), rel, dim=-1)
        dRm[:, :, r0 + k] = (f.r_scale * _skew(axes[k]) @ R).reshape(T, 9)
    dT = torch.zeros(T, 3, m, dtype=dtype)
    for a in range(3):
        dcam[:, :, a, r0 + prob.nrot + a] = f.t_scale
        dT[:, a, r0 + prob.nrot + a] = f.t_scale
    return torch.cat([cam.reshape(T, 3 * P), R.reshape(T, 9), t], 1), torch.cat([dcam.reshape(T, 3 * P, m), dRm, dT], 1)


def _channel_weights(terms: WindowTerms, T: int, P: int) -> tuple[torch.Tensor, ...]:
    """The banded temporal precision of the channels (:func:`_channel_jacobian`'s), :func:`_temporal_weights`."""
    f = terms.prob.f
    dtype = f.dtype
    C = 3 * P + 12
    a = torch.zeros(C, dtype=dtype)
    b = torch.zeros(C, dtype=dtype)
    a[:3 * P] = terms.smooth / (f.sigma.to(dtype) ** 2).repeat(P)
    if terms.joint_accel > 0:
        b[:3 * P] = 1.0 / (terms.joint_accel * terms.dt**2) ** 2
    b[3 * P:3 * P + 9] = 1.0 / terms.rot_accel**2
    b[3 * P + 9:] = 1.0 / terms.accel**2
    if terms.vel_factor is not None:  # per term (T-1, C), (T-2, C): the points' factors where they are unseen
        a = a.expand(max(T - 1, 0), C).clone()
        a[:, :3 * P] *= terms.vel_factor.to(dtype).repeat_interleave(3, dim=1)
    if terms.acc_factor is not None:
        b = b.expand(max(T - 2, 0), C).clone()
        b[:, :3 * P] *= terms.acc_factor.to(dtype).repeat_interleave(3, dim=1)
    return _temporal_weights(T, a, b)


def _data_term(terms: WindowTerms, cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The data term at the points ``cam`` (T, P, 3) with its IRLS weights there: the weights of the point
    channels (T, 3P), their gradient (T, 3P) and the weighted sum of squares."""
    f = terms.prob.f
    dtype = cam.dtype
    T, P, _ = cam.shape
    y, w = f.y[terms.frames].to(dtype), f.w[terms.frames].to(dtype)
    res = (cam - y) / f.sigma.to(dtype)
    s = (res * res).sum(-1)
    wi = w * irls_weight(s, f.opt.loss, f.opt.loss_scale)  # (T, P)
    wd = (wi[..., None] / f.sigma.to(dtype) ** 2).reshape(T, 3 * P)
    return wd, wd * (cam - y).reshape(T, 3 * P), 0.5 * float((wi * s).sum())


def _normal_blocks(Gm: torch.Tensor, q: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """``G^T Q G``'s blocks (diagonal, first and second off-diagonal) for channel Jacobians ``Gm`` (T, C, m)
    and the banded per-channel precision ``q``; the products in float32 (half the time; the step is only a
    proposal: the true objective decides), returned in ``Gm``'s dtype."""
    G = Gm.to(torch.float32)
    q32 = [x.to(torch.float32)[..., None] for x in q]
    return ((G.transpose(1, 2) @ (q32[0] * G)).to(Gm.dtype),
            (G[:-1].transpose(1, 2) @ (q32[1] * G[1:])).to(Gm.dtype),
            (G[:-2].transpose(1, 2) @ (q32[2] * G[2:])).to(Gm.dtype))


def linearise(terms: WindowTerms, z: dict[str, torch.Tensor], R: torch.Tensor, t: torch.Tensor) -> Linearisation:
    """The Gauss-Newton blocks of the window at latents ``z``, rotations ``R`` (T, 3, 3), translations ``t``
    (T, 3), in the optimiser's units of ``terms.prob`` with the rotation increment at zero."""
    prob = terms.prob
    dec, opt = prob.decoder, prob.f.opt
    dtype, T, D = prob.f.dtype, t.shape[0], dec.num_columns
    nlat = sum(q for k, q in prob.dims.items() if k != "residual")  # the nodes' latents come first
    if "residual" in prob.dims and list(prob.dims)[-1] != "residual":
        raise RuntimeError("internal error: the feature residual must be the last latent group")
    lat, dlat, means, Jm = _latents(terms, z, nlat)
    scale = dec._scale.to(dtype)
    dFl = torch.zeros(T, D, nlat, dtype=dtype)  # the features' Jacobian in the latents
    for leaf in dec.model.spec.leaves:
        cols = dec.model.leaf_columns(leaf)
        _, Jl = _gp_mean_jacobian(dec.means[leaf], lat[leaf].to(dtype))
        dFl[:, cols] += (scale[cols][None, :, None] * Jl) @ dlat[leaf]
    has_e, F, kin = "residual" in prob.dims, dec.features(z).to(dtype), terms_kin(terms)
    pts, dP = kin(F)  # (T, P, 3), (T, P, 3, D)
    P = pts.shape[1]
    cam = pts @ R.transpose(-1, -2) + t[:, None, :]
    RdP = torch.einsum("txy,tpyd->tpxd", R, dP).reshape(T, 3 * P, D)
    hid = None if terms.hidden is None else terms.hidden.residuals(F, terms.frames)  # (nh,), (T, nh) x 2
    if hid is not None:  # the columns with a target in this window (the others add nothing)
        on = (hid[2] != 0).any(0)
        hid = (hid[0][on], hid[1][:, on], hid[2][:, on]) if bool(on.any()) else None
    V, r = None, 0
    if has_e:  # the residual in the basis V of the directions the points (and the hidden penalty) see
        de = scale * prob.zs["residual"].to(dtype)  # d features / d residual variable
        dres = prob.zs["residual"].to(dtype) / dec._res_var.to(dtype).sqrt()
        full = torch.isin(torch.arange(D), hid[0] if hid is not None else torch.zeros(0, dtype=torch.int64))
        if torch.allclose(dres, dres[0].expand_as(dres)):
            V = kin.residual_basis(de, full)  # (T, D, r)
        r = D if V is None else V.shape[2]
    r0 = nlat + r
    dcam_x = torch.zeros(T, 3 * P, r0 + prob.nrot + 3, dtype=dtype)
    dcam_x[:, :, :nlat] = RdP @ dFl
    if has_e:
        dcam_x[:, :, nlat:r0] = RdP * de if V is None else (RdP * de) @ V
    ch, Gm = _channel_jacobian(terms, cam, R, t, dcam_x, r0)
    q = _channel_weights(terms, T, P)
    grad_ch = _band_apply(q, ch)
    f_model = 0.5 * float((ch * grad_ch).sum())
    wd, gd, f_data = _data_term(terms, cam)
    q0 = q[0].clone()
    q0[:, :3 * P] += wd
    grad_ch[:, :3 * P] += gd
    f_model += f_data
    H0, H1, H2 = _normal_blocks(Gm, (q0, q[1], q[2]))
    g = (Gm.transpose(1, 2) @ grad_ch[..., None])[..., 0]
    pw = opt.prior_weight
    pr = _prior_residuals(terms, z, lat, dlat, means, Jm)
    if pr is not None:
        r_p, J_p = pr
        H0[:, :nlat, :nlat] += pw * J_p.transpose(1, 2) @ J_p
        g[:, :nlat] += pw * (J_p.transpose(1, 2) @ r_p[..., None])[..., 0]
        f_model += 0.5 * pw * float((r_p * r_p).sum())
    g_null, h_null = None, 0.0
    if has_e:  # the residual's prior
        e = z["residual"].to(dtype) / dec._res_var.to(dtype).sqrt()
        ge = pw * dres * e  # (T, D)
        f_model += 0.5 * pw * float((e * e).sum())
        if V is None:
            idx = nlat + torch.arange(D)
            H0[:, idx, idx] += pw * dres**2
            g[:, idx] += ge
        else:
            h_null = pw * float(dres[0]) ** 2
            H0[:, nlat:r0, nlat:r0] += h_null * torch.eye(r, dtype=dtype)
            gr = (V.transpose(1, 2) @ ge[..., None])[..., 0]
            g[:, nlat:r0] += gr
            g_null = ge - (V @ gr[..., None])[..., 0]
    if hid is not None:  # the hidden-leaf penalty: residuals of features
        hc, rh, sh = hid
        Jh = torch.zeros(T, hc.numel(), Gm.shape[2], dtype=dtype)
        Jh[:, :, :nlat] = sh[..., None] * dFl[:, hc]
        if has_e:
            Jh[:, :, nlat:r0] = torch.diag_embed(sh * de[hc]) @ (torch.eye(D, dtype=dtype)[hc] if V is None
                                                                   else V[:, hc])
        H0 += Jh.transpose(1, 2) @ Jh
        g += (Jh.transpose(1, 2) @ rh[..., None])[..., 0]
        f_model += 0.5 * float((rh * rh).sum())
    return Linearisation(H0, H1, H2, g, f_model, nlat, V, g_null, h_null)


def terms_kin(terms: WindowTerms) -> _Kinematics:
    """The window's forward-kinematics Jacobian (built once per fitter)."""
    f = terms.prob.f
    kin = getattr(f, "_lm_kinematics", None)
    if kin is None:
        kin = f._lm_kinematics = _Kinematics(f)
    return kin


def block_banded_solve(H0: torch.Tensor, H1: torch.Tensor, H2: torch.Tensor, rhs: torch.Tensor,
                       factor_dtype: torch.dtype | None = None) -> torch.Tensor:
    """Solve ``H x = rhs`` for the symmetric positive definite block-pentadiagonal ``H`` with diagonal blocks
    ``H0`` (T, n, n), blocks ``(k, k+1)`` ``H1`` (T-1, n, n) and ``(k, k+2)`` ``H2`` (T-2, n, n); ``rhs``
    (T, n). ``H`` is a band matrix of half-bandwidth ``3n - 1``: LAPACK's band Cholesky (``?pbtrf``, one
    call, ``O(T n^3)``) and its substitution (``?pbtrs``). ``factor_dtype`` (e.g. float32, faster): the
    factor's dtype, followed by one step of iterative refinement in ``rhs``'s dtype.

    Raises
    ------
    numpy.linalg.LinAlgError
        ``H`` is not positive definite in ``factor_dtype``.
    """
    from hgplvm.linalg import _lapack  # scipy's LAPACK, its BLAS held to torch's thread count

    fd = factor_dtype or rhs.dtype
    lapack, limit = _lapack()
    with limit:
        fac = _band_cholesky(lapack, H0.to(fd), H1.to(fd), H2.to(fd))
        x = _band_substitute(lapack, fac, rhs.to(fd)).to(rhs.dtype)
        if fd != rhs.dtype:
            x = x + _band_substitute(lapack, fac, (rhs - _block_matvec(H0, H1, H2, x)).to(fd)).to(rhs.dtype)
    return x


def _block_matvec(H0: torch.Tensor, H1: torch.Tensor, H2: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``H x`` for the blocks of :func:`block_banded_solve` and ``x`` (T, n)."""
    out = (H0 @ x[..., None])[..., 0]
    if x.shape[0] >= 2:
        out[:-1] += (H1 @ x[1:, :, None])[..., 0]
        out[1:] += (H1.transpose(1, 2) @ x[:-1, :, None])[..., 0]
    if x.shape[0] >= 3:
        out[:-2] += (H2 @ x[2:, :, None])[..., 0]
        out[2:] += (H2.transpose(1, 2) @ x[:-2, :, None])[..., 0]
    return out


def _band_cholesky(lapack: Any, H0: torch.Tensor, H1: torch.Tensor, H2: torch.Tensor) -> tuple[np.ndarray, int, int]:
    """The lower band Cholesky factor (LAPACK storage ``ab[i - j, j] = L[i, j]``) of :func:`block_banded_solve`'s
    matrix, with ``T`` and ``n``."""
    T, n = H0.shape[0], H0.shape[1]
    # block column c below the diagonal: [H0[c]; H1[c]^T; H2[c]^T; 0] (4n, n); column j = c n + i of the band
    # is that strip's rows i .. i + 3n - 1 of its column i: a strided view, one copy
    S = torch.zeros(T, 4 * n, n, dtype=H0.dtype)
    S[:, :n] = H0
    S[:T - 1, n:2 * n] = H1.mT
    S[:T - 2, 2 * n:3 * n] = H2.mT
    band = S.as_strided((3 * n, T, n), (n, 4 * n * n, n + 1)).reshape(3 * n, T * n).numpy()
    pbtrf = lapack.spbtrf if H0.dtype == torch.float32 else lapack.dpbtrf
    c, info = pbtrf(band, lower=1, overwrite_ab=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"the block-banded matrix is not positive definite (frame {(info - 1) // n})")
    return c, T, n


def _band_substitute(lapack: Any, fac: tuple[np.ndarray, int, int], rhs: torch.Tensor) -> torch.Tensor:
    """``(L L^T)^-1 rhs`` for the factor of :func:`_band_cholesky` and ``rhs`` (T, n)."""
    c, T, n = fac
    pbtrs = lapack.spbtrs if c.dtype == np.float32 else lapack.dpbtrs
    x, info = pbtrs(c, rhs.reshape(-1).numpy(), lower=1)
    if info != 0:
        raise RuntimeError(f"internal error: ?pbtrs failed with info {info}")
    return torch.from_numpy(np.ascontiguousarray(x)).reshape(T, n)


def _apply(prob: Any, z: dict[str, torch.Tensor], R: torch.Tensor, t: torch.Tensor, d: torch.Tensor):
    """Latents, rotations, translations after the step ``d`` (T, n) in the optimiser's units."""
    f = prob.f
    out, o = {}, 0
    for k, q in prob.dims.items():
        out[k] = z[k] + d[:, o:o + q] * prob.zs[k].to(d.dtype)
        o += q
    w = d[:, o:o + prob.nrot] * f.r_scale
    dR = axis_angle_to_matrix(w * f.u.to(d.dtype) if prob.nrot == 1 else w)
    return out, dR @ R, t + d[:, o + prob.nrot:o + prob.nrot + 3] * f.t_scale


def lm_window(terms: WindowTerms, objective: Callable[..., torch.Tensor], z: dict[str, torch.Tensor],
              R: torch.Tensor, t: torch.Tensor, *, iters: int = 10, tol: float = 1e-6, damping: float = 1e-3,
              stats: dict | None = None) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Levenberg-Marquardt on one window (module docstring).

    Parameters
    ----------
    terms
        The window's terms.
    objective
        ``objective(z, R, t) -> scalar``: the true window objective (the arbiter of every step).
    z, R, t
        Start: latents ``{group: (T, q)}``, rotations (T, 3, 3), translations (T, 3).
    iters
        Linearisations at most (each followed by up to 10 damped tries).
    tol
        Stop when an accepted step lowers the objective by less than ``tol`` times its value.
    damping
        Initial damping relative to the mean diagonal of the Gauss-Newton matrix.
    stats
        Filled with ``objective`` (its values after each accepted step), ``rejected`` (steps that would not
        have lowered it) and ``linearisations``.

    Returns
    -------
    The latents, rotations and translations of the last accepted step.
    """
    if not lm_supported(terms.prob.decoder):
        raise ValueError("solver='lm' needs a tree H-GPLVM with RBF kernels on every node "
                         f"(got a {type(terms.prob.decoder).__name__}); use solver='lbfgs' or 'auto'")
    st = stats if stats is not None else {}
    st.update(objective=[], rejected=0, linearisations=0)
    with torch.no_grad():
        f = float(objective(z, R, t))
    st["objective"].append(f)
    lam, nu = None, 2.0
    for _ in range(iters):
        with torch.no_grad():
            lin = linearise(terms, z, R, t)
        st["linearisations"] += 1
        if lam is None:
            lam = damping * float(torch.diagonal(lin.H0, dim1=1, dim2=2).mean())
        accepted = False
        for _ in range(10):
            try:
                d, pred = lin.step(lam)
            except np.linalg.LinAlgError:
                lam, nu = lam * nu, nu * 2
                continue
            z1, R1, t1 = _apply(terms.prob, z, R, t, d)
            with torch.no_grad():
                f1 = float(objective(z1, R1, t1))
            if math.isfinite(f1) and f1 < f:
                rho = (f - f1) / max(pred, 1e-300)
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                done = (f - f1) < tol * abs(f)
                z, R, t, f = z1, R1, t1, f1
                st["objective"].append(f)
                accepted = True
                break
            st["rejected"] += 1
            lam, nu = lam * nu, nu * 2
        if not accepted or done:
            break
    return z, R, t
