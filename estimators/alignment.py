"""Closed-form rigid alignment of posed points, batched: the start search of :mod:`estimators.fitting`.

Conventions: points ``(..., P, 3)``, per-point weights ``(..., P)`` (0 removes a point), rotations act on
column vectors (``x' = R x``), ``u`` a unit up axis ``(3,)``. Rotation maths (Rodrigues' formula, the
minimal rotation between two directions) comes from :mod:`skeleton.rotations`; only what is specific to
alignment lives here.

- :func:`yaw_align`: every pool pose against every frame, rotating about ``u`` only (a level camera): the
  weighted squared residual after the best yaw and translation, in closed form (``atan2`` of two sums);
  :func:`yaw_pool` precomputes the pool side once.
- :func:`yaw_align_pairs`: the same for paired poses (a frame and its own candidates).
- :func:`kabsch`: the weighted best rotation and translation (any rotation; SVD with the reflection fixed).
- :func:`distance_prescreen`: a rotation-invariant pre-screen on pairwise point distances.
"""

from __future__ import annotations

import torch

from skeleton.rotations import rotation_between

__all__ = [
    "sum3",
    "cross_axis",
    "up_rotation",
    "yaw_rotation",
    "yaw_pool",
    "yaw_align",
    "yaw_align_pairs",
    "yaw_fit_pairs",
    "yaw_fit_products",
    "pair_products",
    "kabsch",
    "weighted_centroid",
    "distance_prescreen",
]


def sum3(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1)`` for a last dimension of 3, as a matrix-vector product (torch's reduction over a last
    dimension of 3 is an order of magnitude slower on CPU; measured in bench/bench_fitting.py's notes)."""
    return x @ x.new_ones(3)


def cross_axis(u: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``u x q`` for one axis ``u`` (3,) and vectors ``q`` (..., 3), elementwise (cheaper than linalg.cross)."""
    u0, u1, u2 = (float(v) for v in u)
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    return torch.stack([u1 * z - u2 * y, u2 * x - u0 * z, u0 * y - u1 * x], dim=-1)


def up_rotation(up: torch.Tensor) -> torch.Tensor:
    """``(3, 3)``: the smallest rotation taking the model's up (+y) to ``up`` (3,)."""
    y = torch.tensor([0.0, 1.0, 0.0], dtype=up.dtype)
    return rotation_between(y, up)


def yaw_rotation(theta: torch.Tensor, u: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)``: ``Rot(u, theta) @ U`` for angles ``theta`` (...) about the unit axis ``u`` (3,).

    Rodrigues' formula with the axis fixed, ``u u^T + cos(theta) (I - u u^T) + sin(theta) [u]_x`` (the same
    matrix as :func:`skeleton.rotations.axis_angle_to_matrix` of ``theta u``, in three batched operations
    instead of its general path: the alignments call this six times a fit)."""
    _, P, IP, K = _yaw_forms(u, theta.dtype, theta.device)
    c, s = torch.cos(theta)[..., None, None], torch.sin(theta)[..., None, None]
    return (P + c * IP + s * K) @ U


def weighted_centroid(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``(..., 3)``: the ``w``-weighted mean of points ``x`` (..., P, 3) (weights (..., P), floored sum)."""
    W = w.sum(-1).clamp_min(1e-12)
    return (w.unsqueeze(-2) @ x).squeeze(-2) / W[..., None]


def yaw_pool(Q: torch.Tensor, u: torch.Tensor) -> dict[str, torch.Tensor]:
    """Pool-side matrices of :func:`yaw_align` (computed once per pool): Q (N, P, 3), up axis u (3,)."""
    N = Q.shape[0]
    Qpar = (Q @ u)[..., None] * u
    Qx = cross_axis(u, Q)
    return {
        "perpT": (Q - Qpar).reshape(N, -1).T.contiguous(),  # (3P, N)
        "crossT": Qx.reshape(N, -1).T.contiguous(),
        "parT": Qpar.reshape(N, -1).T.contiguous(),
        "sq": sum3(Q * Q).T.contiguous(),  # (P, N)
        "coords": Q.permute(2, 1, 0).contiguous(),  # (3, P, N)
    }


def yaw_align(a: torch.Tensor, w: torch.Tensor, Q: torch.Tensor, u: torch.Tensor,
              pool: dict[str, torch.Tensor] | None = None, angles: bool = True,
              ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Closed-form weighted alignment about the up axis ``u`` of every pool pose to every frame.

    a (B, P, 3) frames (0 where missing), w (B, P), Q (N, P, 3) pool poses (up = u); ``pool`` from
    :func:`yaw_pool`. Returns the weighted squared residual (B, N), the angles (B, N) (None unless
    ``angles``), and the centroids a0 (B, 3).
    """
    pool = yaw_pool(Q, u) if pool is None else pool
    B = a.shape[0]
    W = w.sum(-1).clamp_min(1e-12)  # (B,)
    a0 = (w.unsqueeze(-2) @ a).squeeze(-2) / W[:, None]
    ac = (a - a0[:, None]) * (w[..., None] > 0)
    wa = (w[..., None] * ac).reshape(B, -1)  # (B, 3P)
    C = wa @ pool["perpT"]
    Sv = wa @ pool["crossT"]
    Pv = wa @ pool["parT"]
    theta = torch.atan2(Sv, C) if angles else None
    value = Pv + torch.sqrt(C * C + Sv * Sv)
    wq = [w @ pool["coords"][k] for k in range(3)]  # W * q0, 3 x (B, N)
    wq2 = w @ pool["sq"]  # (B, N)
    Ea = (w * sum3(ac * ac)).sum(-1)  # (B,)
    E = Ea[:, None] + wq2 - (wq[0] * wq[0] + wq[1] * wq[1] + wq[2] * wq[2]) / W[:, None] - 2 * value
    return E.clamp_min(0.0), theta, a0


def _pair_moments(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor, u: torch.Tensor):
    """Centroids a0, q0 (..., 3), centred points and the yaw alignment's moments of paired poses: with
    ``M = sum_p w_p ac_p qc_p^T`` (one batched product), ``par = u^T M u``, ``C = tr M - par`` and
    ``S = sum_ij [u]_x,ij M_ij`` (= ``sum_p w_p ac_p . (u x qc_p)``)."""
    W = w.sum(-1).clamp_min(1e-12)
    wt = w.unsqueeze(-2)
    a0 = (wt @ a).squeeze(-2) / W[..., None]
    q0 = (wt @ q).squeeze(-2) / W[..., None]
    ac, qc = a - a0[..., None, :], q - q0[..., None, :]
    M = (ac * w[..., None]).transpose(-1, -2) @ qc
    u0, u1, u2 = (float(v) for v in u)
    Mu = M @ u.to(M.dtype)
    par = Mu @ u.to(M.dtype)
    C = M.diagonal(dim1=-2, dim2=-1).sum(-1) - par
    S = u0 * (M[..., 2, 1] - M[..., 1, 2]) + u1 * (M[..., 0, 2] - M[..., 2, 0]) + u2 * (M[..., 1, 0] - M[..., 0, 1])
    return a0, q0, ac, qc, par, C, S


def yaw_align_pairs(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor, u: torch.Tensor,
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closed-form yaw alignment of paired poses: a, q (..., P, 3), w (..., P) -> (E, theta, a0)."""
    a0, _, ac, qc, par, C, S = _pair_moments(a, w, q, u)
    theta = torch.atan2(S, C)
    E = (w * (sum3(ac * ac) + sum3(qc * qc))).sum(-1) - 2 * (par + torch.sqrt(C * C + S * S))
    return E.clamp_min(0.0), theta, a0


def _yaw_forms(u: torch.Tensor, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
    """For the unit axis ``u``: ``forms`` (9, 2), the linear maps of a flattened moment ``M`` to the yaw
    alignment's ``C = tr M - u^T M u`` and ``S = sum_ij [u]_x,ij M_ij``, and Rodrigues' ``u u^T``, ``I - u u^T``
    and ``[u]_x`` (3, 3), once per axis and dtype."""
    key = (tuple(float(v) for v in u), dtype, str(device))
    out = _FORMS.get(key)
    if out is None:
        uu = torch.tensor(key[0], dtype=torch.float64)
        P = torch.outer(uu, uu)
        u0, u1, u2 = key[0]
        K = torch.tensor([[0.0, -u2, u1], [u2, 0.0, -u0], [-u1, u0, 0.0]], dtype=torch.float64)
        forms = torch.stack([(torch.eye(3, dtype=torch.float64) - P).reshape(9), K.reshape(9)], 1)
        out = tuple(x.to(dtype=dtype, device=device) for x in (forms, P, torch.eye(3, dtype=torch.float64) - P, K))
        _FORMS[key] = out
    return out


_FORMS: dict[tuple, tuple[torch.Tensor, ...]] = {}


def pair_products(a: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``(..., P, 16)``: per point of paired poses a, q (..., P, 3) the products that :func:`yaw_fit_products`
    sums with weights: ``vec(a_p q_p^T)`` (9), ``a_p`` (3), ``q_p`` (3) and 1, computed once for the rounds
    of a robust (IRLS) alignment, where only the weights change."""
    outer = (a.unsqueeze(-1) * q.unsqueeze(-2)).flatten(-2)
    return torch.cat([outer, a, q, torch.ones_like(a[..., :1])], -1)


def yaw_fit_products(Z: torch.Tensor, w: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`yaw_fit_pairs` from the pairs' :func:`pair_products` ``Z`` (..., P, 16) and weights w (..., P)."""
    forms, P, IP, K = _yaw_forms(u, Z.dtype, Z.device)
    S = (w.unsqueeze(-2) @ Z).squeeze(-2)  # (..., 16): sum w a q^T, sum w a, sum w q, W
    W = S[..., 15:16].clamp_min(1e-12)
    sa, q0 = S[..., 9:12], S[..., 12:15] / W
    M = S[..., :9] - (sa.unsqueeze(-1) * q0.unsqueeze(-2)).flatten(-2)  # sum w (a - a0)(q - q0)^T
    CS = M @ forms  # (..., 2): C, S
    r = torch.linalg.vector_norm(CS, dim=-1, keepdim=True)
    cs = torch.where(r > 0, CS / r.clamp_min(1e-300), torch.tensor([1.0, 0.0], dtype=Z.dtype, device=Z.device))
    R = P + cs[..., 0, None, None] * IP + cs[..., 1, None, None] * K
    return R, sa / W - (R @ q0.unsqueeze(-1)).squeeze(-1)


def yaw_fit_pairs(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor, u: torch.Tensor,
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The weighted least-squares rotation about ``u`` (..., 3, 3) and translation (..., 3) with
    ``q R^T + t ~ a`` of paired poses a, q (..., P, 3) (weights w (..., P)): :func:`yaw_align_pairs`' angle
    with the translation of the same centroids.

    All weighted sums come from one batched product with the pairs' :func:`pair_products` (an IRLS loop
    computes those once: :func:`yaw_fit_products`); the moment ``M = sum_p w_p (a_p - a0)(q_p - q0)^T`` as
    ``sum_p w_p a_p q_p^T - W a0 q0^T``, ``C`` and ``S`` from it by one (9, 2) product, the rotation's cosine
    and sine as ``(C, S) / |(C, S)|`` instead of through the angle: the robust alignments' inner step in a
    dozen tensor operations (one call 1.45x faster than through :func:`_pair_moments`, three IRLS rounds of the
    multi-start's 384 x 16 candidates 2.2x; the same rotation to ~1e-15, bench/RESULTS.md "estimators: the dog
    encoder", session 14)."""
    return yaw_fit_products(pair_products(a, q), w, u)


def kabsch(a: torch.Tensor, w: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted Kabsch: rotation (M, 3, 3) and translation (M, 3) with R q + t ~ a; a, q (M, P, 3), w (M, P)."""
    W = w.sum(-1).clamp_min(1e-12)
    a0 = (w[..., None] * a).sum(1) / W[:, None]
    q0 = (w[..., None] * q).sum(1) / W[:, None]
    H = torch.einsum("mp,mpi,mpj->mij", w, q - q0[:, None], a - a0[:, None])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    t = a0 - (R @ q0[..., None])[..., 0]
    return R, t


def distance_prescreen(a: torch.Tensor, w: torch.Tensor, Q: torch.Tensor, K: int) -> torch.Tensor:
    """Rotation-invariant pre-screen: the ``K`` pool poses (indices (B, K)) of ``Q`` (N, P, 3) whose pairwise
    point distances are nearest (weighted squared differences) to those of the frames ``a`` (B, P, 3)."""
    P = a.shape[1]
    iu = torch.triu_indices(P, P, 1)
    da = (a[:, iu[0]] - a[:, iu[1]]).norm(dim=-1)  # (B, pairs)
    wa = w[:, iu[0]] * w[:, iu[1]]
    dq = (Q[:, iu[0]] - Q[:, iu[1]]).norm(dim=-1)  # (N, pairs)
    E = (wa * da * da).sum(-1, keepdim=True) - 2 * (wa * da) @ dq.T + wa @ (dq * dq).T
    return torch.topk(E, min(K, Q.shape[0]), dim=1, largest=False).indices
