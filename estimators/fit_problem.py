"""The pieces of one call of :func:`estimators.fitting.fit_to_joints`: the body, a stage's objective, starts.

- :class:`Body`: feature rows -> local rotations and root -> points (forward kinematics) in the model frame;
- :class:`StageProblem`: one stage's packing of variables (latents in units of their lengthscales, a
  rotation increment, the translation in units of sigma) and its batched objective
  ``sum_j W_j rho(|x_j - y_j| / sigma) + prior_weight * (-log p(z))``;
- :class:`Fitter`: the data of the call (joints, weights, noise scale, up axis), the start search over
  the training poses (closed-form alignment, :mod:`estimators.alignment`) and the stage runs
  (:func:`hgplvm.optim.batched_lbfgs`).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING

import numpy as np
import torch

from hgplvm.optim import batched_lbfgs
from skeleton import Skeleton, forward_kinematics
from skeleton.features import FeatureLayout
from skeleton.rotations import axis_angle_to_matrix

from ._cache import cache_of
from .alignment import (
    distance_prescreen,
    kabsch,
    pair_products,
    sum3,
    up_rotation,
    yaw_align,
    yaw_fit_products,
    yaw_pool,
)
from .decoding import Decoder
from .fit_state import Hypotheses, StageResult
from .robust import irls_weight, rho

if TYPE_CHECKING:
    from .dog import DogModel
    from .fit_options import FitOptions

__all__ = ["Body", "StageProblem", "Fitter"]


@lru_cache(maxsize=16)
def _up_rotation(u: tuple[float, ...]) -> torch.Tensor:
    """:func:`~estimators.alignment.up_rotation` of the unit axis ``u`` (float64), once per axis (a fit's fixed
    cost: ~0.4 ms of a 120-frame encoder fit's ~19, bench/RESULTS.md "estimators: the dog encoder", session 14)."""
    return up_rotation(torch.tensor(u, dtype=torch.float64))


class Body:
    """Features -> points in the model frame (``P`` = joints or joints + end sites)."""

    def __init__(self, layout: FeatureLayout, sk: Skeleton, num_points: int, dtype: torch.dtype) -> None:
        self.layout, self.dtype = layout, dtype
        self.sites = num_points > sk.num_joints
        self.set_skeleton(sk)

    def set_skeleton(self, sk: Skeleton) -> None:
        """Use the bone lengths of ``sk`` (same topology), e.g. after a shape update."""
        self.sk = sk
        self.offsets = torch.tensor(np.array(sk.offsets), dtype=self.dtype)
        self.site_offsets = torch.tensor(np.array(sk.end_site_offsets), dtype=self.dtype)

    def pose(self, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Local rotations (B, J, 3, 3) and root position (B, 3) of feature rows ``Y`` (B, D)."""
        R, root = self.layout.from_features(Y)
        return R, root

    def points(self, Y: torch.Tensor) -> torch.Tensor:
        """``(B, P, 3)`` points (model frame) of feature rows ``Y`` (B, D)."""
        R, root = self.pose(Y)
        return self.points_of_pose(R, root)

    def points_of_pose(self, R: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
        """``(B, P, 3)`` points of local rotations ``R`` (B, J, 3, 3) and root positions (B, 3)."""
        return forward_kinematics(self.sk, R, root, offsets=self.offsets, include_end_sites=self.sites,
                                  end_site_offsets=self.site_offsets if self.sites else None)


class StageProblem:
    """Packing of one stage's variables and its batched objective (rows: hypotheses).

    Parameters
    ----------
    fitter
        The call's data and options.
    decoder
        The stage's decoder (its reference already set).
    data_rows : (M,)
        The frame (index into the fitter's joints) of every row.
    R0 : (M, 3, 3)
        Reference rotation of every row; the optimised rotation is an increment applied before it.
    """

    def __init__(self, fitter: Fitter, decoder: Decoder, data_rows: torch.Tensor, R0: torch.Tensor) -> None:
        self.f, self.decoder, self.data_rows = fitter, decoder, data_rows
        self.R0 = R0
        self.nrot = 1 if fitter.opt.rotation == "yaw" else 3
        self.dims = dict(decoder.dims)
        self.nlat = sum(self.dims.values())
        self.n = self.nlat + self.nrot + 3
        # optimiser units: a latent dimension in units of its lengthscale (equal curvature), the rotation in
        # r_scale radians, the translation in units of sigma
        scales = decoder.latent_scales() if fitter.opt.scale_latents else {}
        self.zs = {k: scales.get(k, torch.ones(q, dtype=fitter.dtype)).to(fitter.dtype) for k, q in self.dims.items()}
        cols = decoder.leaf_columns()
        self.hidden = None if cols is None else fitter.hidden_leaves(cols, data_rows)  # (M, L) or None

    def pack(self, z: Mapping[str, torch.Tensor], t: torch.Tensor) -> torch.Tensor:
        """``(M, n)`` optimiser variables of latents ``z`` and translations ``t`` (M, 3) (no rotation increment)."""
        M = t.shape[0]
        parts = [z[k].reshape(M, -1) / self.zs[k] for k in self.dims]
        rot = torch.zeros(M, self.nrot, dtype=t.dtype)
        return torch.cat(parts + [rot, t / self.f.t_scale], dim=1)

    def unpack(self, x: torch.Tensor, rows: torch.Tensor,
               ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        """Latents, rotation (M, 3, 3) and translation (M, 3) of variables ``x`` of rows ``rows``."""
        z, start = {}, 0
        for k, q in self.dims.items():
            z[k] = x[:, start:start + q] * self.zs[k]
            start += q
        w = x[:, start:start + self.nrot] * self.f.r_scale
        start += self.nrot
        t = x[:, start:start + 3] * self.f.t_scale
        dR = axis_angle_to_matrix(w * self.f.u if self.nrot == 1 else w)
        R = dR @ self.R0[rows]
        return z, R, t

    def __call__(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``(M,)`` the objective of variables ``x`` (M, n) of rows ``rows`` (M,)."""
        z, R, t = self.unpack(x, rows)
        return self.objective(z, R, t, rows)

    def objective(self, z: Mapping[str, torch.Tensor], R: torch.Tensor, t: torch.Tensor, rows: torch.Tensor,
                  features: torch.Tensor | None = None, points: torch.Tensor | None = None) -> torch.Tensor:
        """``(M,)`` the objective of latents ``z``, rotations ``R`` (M, 3, 3) and translations ``t`` (M, 3) of
        rows ``rows`` (M,); ``features``: ``decoder.features(z)`` when the caller has it; ``points``: and
        ``body.points(features)`` (M, P, 3), model frame."""
        dec = self.decoder.subset(rows)
        pts = points if points is not None else self.f.body.points(dec.features(z) if features is None else features)
        cam = pts @ R.transpose(-1, -2) + t[:, None, :]
        d = self.data_rows[rows]
        res = (cam - self.f.y[d]) / self.f.sigma
        opt = self.f.opt
        data = (self.f.w[d] * rho(sum3(res * res), opt.loss, opt.loss_scale)).sum(-1)
        hidden = None if self.hidden is None else self.hidden[rows]
        prior = dec.neg_log_prior(z, hidden) if self.nlat else torch.zeros_like(data)
        return data + opt.prior_weight * prior


class Fitter:
    """The data of one fit (joints ``y`` (T, P, 3) with 0 for missing, weights ``w`` (T, P)), the start
    search and the stage runs."""

    def __init__(self, model: DogModel, X: np.ndarray, W: np.ndarray, sk: Skeleton, opt: FitOptions) -> None:
        self.model, self.opt = model, opt
        self.dtype = torch.float64 if opt.dtype == "float64" else torch.float32
        self.body = Body(model.layout, sk, X.shape[1], self.dtype)
        self.y = torch.as_tensor(np.nan_to_num(X, nan=0.0), dtype=self.dtype)
        self.w = torch.as_tensor(W, dtype=self.dtype)
        sig = np.broadcast_to(np.asarray(opt.sigma, dtype=np.float64), (3,))
        if not (np.all(np.isfinite(sig)) and np.all(sig > 0)):
            raise ValueError(f"sigma must be positive, got {opt.sigma}")
        self.sigma = torch.as_tensor(sig.copy(), dtype=self.dtype)
        u = torch.as_tensor(np.asarray(opt.up, dtype=np.float64))
        if u.shape != (3,) or not float(u.norm()) > 0:
            raise ValueError(f"up must be a non-zero 3-vector, got {opt.up}")
        self.u = (u / u.norm()).to(self.dtype)
        self.U = _up_rotation(tuple(float(v) for v in self.u.double())).to(self.dtype).clone()
        self.t_scale = float(sig.mean())
        self.r_scale = 0.1
        self._yaw_pools: dict[tuple, dict[str, torch.Tensor]] = {}

    # -------------------------------------------------------------- pool
    def _pool_key(self, decoder: Decoder) -> tuple:
        prior = self.model.prior
        return (type(decoder).__name__, getattr(decoder, "free", None), self.body.sites, self.dtype,
                self.body.offsets.numpy().tobytes(),
                tuple(int(p._version) for p in getattr(prior, "parameters", lambda: [])()))

    def pool_points(self, decoder: Decoder) -> torch.Tensor:
        """Pool poses' points in the model frame rotated so that up is ``u``: (N, P, 3). The model-frame
        points are cached beside the prior (:func:`estimators._cache.cache_of`) for later calls."""
        cache = cache_of(self.model.prior, "fit_pool_points")
        key = self._pool_key(decoder)
        if key not in cache:
            F = decoder.pool_features().to(self.dtype)
            with torch.no_grad():
                cache[key] = torch.cat([self.body.points(F[i:i + self.opt.chunk])
                                        for i in range(0, F.shape[0], self.opt.chunk)])
        return cache[key] @ self.U.T

    def select_starts(self, decoder: Decoder, frames: torch.Tensor, extra: torch.Tensor | None,
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Start candidates of ``frames``: pool index (B, S), rotation (B, S, 3, 3), translation (B, S, 3).

        ``extra`` (B, k): pool indices every frame also tries (warm starts)."""
        opt = self.opt
        Q = self.pool_points(decoder)
        a, w = self.y[frames], self.w[frames]
        K = min(opt.candidates, Q.shape[0])
        with torch.no_grad():
            if opt.rotation == "yaw":
                key = self._pool_key(decoder)
                if key not in self._yaw_pools:
                    self._yaw_pools = {key: yaw_pool(Q, self.u)}
                E, _, _ = yaw_align(a, w, Q, self.u, self._yaw_pools[key], angles=False)
                idx = torch.topk(E, K, dim=1, largest=False).indices  # (B, K)
            else:
                idx = distance_prescreen(a, w, Q, K)
            if extra is not None:
                idx = torch.cat([idx, extra], dim=1)
            Rr, t, score = self._realign(a, w, Q, idx)
            S = min(opt.starts, idx.shape[1])
            best = torch.topk(score, S, dim=1, largest=False).indices
            pick = torch.gather(idx, 1, best)
            Rb = torch.gather(Rr, 1, best[..., None, None].expand(-1, -1, 3, 3)) @ self.U
            tb = torch.gather(t, 1, best[..., None].expand(-1, -1, 3))
        return pick, Rb, tb

    def _realign(self, a: torch.Tensor, w: torch.Tensor, Q: torch.Tensor, idx: torch.Tensor,
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Robust re-alignment of candidates ``idx`` (B, K) to their frames: Kabsch (full) or yaw (level)
        with IRLS weights, three rounds. Returns rotation (B, K, 3, 3), translation (B, K, 3), robust
        objective (B, K)."""
        opt = self.opt
        Bn, Kc = idx.shape
        q = Q[idx.reshape(-1)].reshape(Bn, Kc, -1, 3)
        ar = a[:, None].expand(-1, Kc, -1, -1)
        wr = w[:, None].expand(-1, Kc, -1)
        ww = wr.clone()
        Z = pair_products(ar, q) if opt.rotation == "yaw" else None
        for _ in range(3):
            if Z is not None:
                Rr, t = yaw_fit_products(Z, ww, self.u)
            else:
                Rr, t = kabsch(ar.reshape(Bn * Kc, -1, 3), ww.reshape(Bn * Kc, -1), q.reshape(Bn * Kc, -1, 3))
                Rr, t = Rr.reshape(Bn, Kc, 3, 3), t.reshape(Bn, Kc, 3)
            res = (q @ Rr.transpose(-1, -2) + t[..., None, :] - ar) / self.sigma
            s = sum3(res * res)
            ww = wr * irls_weight(s, opt.loss, opt.loss_scale)
        return Rr, t, (wr * rho(s, opt.loss, opt.loss_scale)).sum(-1)

    @cached_property
    def _part_index(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(J,) body part of every joint (-1: none) and the (P, parts) one-hot of every point's part."""
        layout, sk = self.body.layout, self.body.sk
        owner = {n: p for p, js in layout.parts.items() for n in js}
        names = list(dict.fromkeys(owner.values()))
        jp = torch.tensor([names.index(owner[n]) if n in owner else -1 for n in sk.names])
        P = self.w.shape[1]
        pp = torch.cat([jp, jp[torch.as_tensor(np.array(sk.end_site_parents), dtype=torch.int64)]])[:P]
        onehot = torch.stack([(pp == k) for k in range(len(names))], 1).to(self.w.dtype)  # (P, parts)
        return jp, onehot

    def unseen_joints(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, J) joints whose body part has no point of positive weight in the frame."""
        jp, onehot = self._part_index
        seen = (self.w[frames] > 0).to(self.w.dtype) @ onehot > 0  # (B, parts)
        out = torch.zeros(frames.numel(), jp.numel(), dtype=torch.bool)
        known = jp >= 0
        out[:, known] = ~seen[:, jp[known]]
        return out

    def column_points(self) -> torch.Tensor:
        """(D, P) bool: the points whose position depends on each feature column (a rotation column moves
        its joint's descendants, the root's height column every point)."""
        layout, sk = self.body.layout, self.body.sk
        P = self.w.shape[1]
        J = sk.num_joints
        parents = np.asarray(sk.parents)
        anc = np.zeros((J, J), dtype=bool)  # anc[i, j]: j is a strict ancestor of joint i
        for i in range(1, J):
            anc[i] = anc[parents[i]]
            anc[i, parents[i]] = True
        esp = np.asarray(sk.end_site_parents, dtype=np.int64)
        # moved[j, p]: point p moves with the rotation of joint j (joints then end sites, as the input)
        moved = np.concatenate([anc.T, (anc[esp] | (np.arange(J)[None, :] == esp[:, None])).T], axis=1)[:, :P]
        dep = np.zeros((layout.num_columns, P), dtype=bool)
        for name, (a, b) in layout.joint_columns.items():
            dep[a:b] = moved[sk.index(name)]
        if layout.height_column >= 0:
            dep[layout.height_column] = True
        return torch.as_tensor(dep)

    def hidden_leaves(self, leaf_columns: list[torch.Tensor], frames: torch.Tensor) -> torch.Tensor:
        """(M, L) bool: leaves no point of positive weight of frame ``frames[m]`` depends on."""
        dep = self.column_points()
        leaf_pts = torch.stack([dep[c].any(0) for c in leaf_columns], 1).to(self.w.dtype)  # (P, L)
        return ((self.w[frames] > 0).to(self.w.dtype) @ leaf_pts) == 0

    # -------------------------------------------------------------- stages
    def run_stage(self, decoder: Decoder, start: Hypotheses, data_rows: torch.Tensor, iters: int, desc: str,
                  progress: bool, pool_index: torch.Tensor | None = None) -> StageResult:
        """Optimise every row of ``start`` (its latents and transform; its objective is ignored) for ``iters``
        L-BFGS iterations; ``data_rows`` (M,) the frame of each row; ``pool_index`` says the start latents
        are those training frames' (see :meth:`Decoder.set_reference`)."""
        decoder.set_reference(start.latents, pool_index)
        prob = StageProblem(self, decoder, data_rows, start.rotation)
        x0 = prob.pack(start.latents, start.translation)
        rows = torch.arange(x0.shape[0])
        x, f, stats = batched_lbfgs(prob, x0, max_iter=iters, history=self.opt.history, tol=self.opt.tol,
                                    progress=progress, desc=desc)
        with torch.no_grad():
            z, R, t = prob.unpack(x, rows)
        hyp = Hypotheses({k: v.detach() for k, v in z.items()}, R.detach(), t.detach(), f)
        return StageResult(hyp, int(stats["evaluations"]))
