"""The conditional of hidden columns over time, as a kernel mixture over the frames of training sequences.

Why. One frame cannot say where a hidden limb is: a leg swinging forward and one swinging back can sit
beside the same pose of the rest of the body. A clip says more: the rest of the body's motion over a
fraction of a second gives the phase of the movement, and a limb hidden for a second is visible just
before and after the gap. :class:`hgplvm.conditional.LeafConditional` weighs the training frames by one
frame's visible columns; this module weighs the frames of training *sequences* by a window of frames.

What. The particles are the frames of the training sequences (consecutive rows of each sequence, one
time step apart; the caller resamples them to the query's frame rate). For a query sequence ``Y`` (T, D)
with an observation mask ``M`` (T, D), frame ``t`` and particle ``n`` (frame ``j`` of training sequence
``c``) are compared over the offsets ``o`` of a window::

    d2[t, n] = sum_o  omega_o  sum_d  M[t+o, d] c_d ((Y[t+o, d] - P_c[j+o, d]) / s_d)^2

with ``s_d`` a per-column scale (the particles' standard deviation, floored), ``c_d`` a column weight (the
target columns' own weight where they are observed at other frames: the hidden limb's features at the
gap's ends) and ``omega_o`` the offsets' weights. An offset that leaves the query sequence (``t + o``
outside ``[0, T)``) is left out of that frame's sum; a particle whose ``j + o`` leaves its own sequence
is not a candidate for a frame that uses that offset, so no comparison crosses a sequence boundary.
The weights are a k-nearest-neighbour kernel with adaptive widths (as ``LeafConditional(adaptive=True)``):
``w_n ~ exp(-d2[t, n] / (2 b^2 d2_K[t]))`` over the ``K`` particles of smallest distance, ``d2_K`` the
K-th smallest. The output is the mixture's mean and variance of the target columns at the centre frame
``j`` of each particle.

A frame with nothing observed in its whole window gets the unweighted mean and variance of the
particles (the prior); a frame whose target columns are observed is predicted like any other (the
offset 0 term then includes them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["TemporalConditional"]


def _as_index(columns: Any, D: int, what: str) -> torch.Tensor:
    if isinstance(columns, slice):
        idx = torch.arange(D)[columns]
    else:
        idx = torch.as_tensor(np.asarray(columns), dtype=torch.int64).reshape(-1)
    if idx.numel() == 0:
        raise ValueError(f"{what} is empty")
    if int(idx.min()) < 0 or int(idx.max()) >= D:
        raise ValueError(f"{what} must index columns 0..{D - 1}, got {idx.tolist()[:8]}...")
    if torch.unique(idx).numel() != idx.numel():
        raise ValueError(f"{what} has repeated columns")
    return idx


class TemporalConditional:
    """The temporal particle conditional of hidden columns (module docstring).

    Parameters
    ----------
    sequences
        The training sequences, each ``(T_c, D)`` (one time step between consecutive rows; at least one
        row; finite). Columns in the units of the queries (e.g. a model's standardised features).
    offsets
        The window's frame offsets (integers; 0 is the frame itself); e.g. ``(-6, -3, 0, 3, 6)``.
    offset_weights
        ``omega_o`` per offset (positive; default all 1).
    neighbours
        ``K``, the particles kept per frame.
    bandwidth
        ``b``, relative to each frame's K-th distance (> 0).
    stride
        Every ``stride``-th frame of each sequence is a particle centre (the offsets still index the
        sequence's own consecutive frames): fewer particles, same time step.
    scale
        ``s_d`` (D,): per-column scale; default the particles' standard deviation, floored at 1 % of the
        largest one.

    Attributes
    ----------
    num_particles : int
        The particle centres kept.
    sequence_of, frame_of : Tensor (num_particles,)
        Each centre's sequence and frame within it.
    """

    def __init__(self, sequences: Sequence[Any], *, offsets: Sequence[int] = (-6, -3, 0, 3, 6),
                 offset_weights: Sequence[float] | None = None, neighbours: int = 10, bandwidth: float = 0.5,
                 stride: int = 1, scale: Any = None) -> None:
        if len(sequences) == 0:
            raise ValueError("TemporalConditional needs at least one training sequence")
        seqs: list[torch.Tensor] = []
        for c, s in enumerate(sequences):
            a = torch.as_tensor(np.asarray(s, dtype=np.float64))
            if a.ndim != 2 or a.shape[0] < 1:
                raise ValueError(f"training sequence {c} must be a (T, D) array with T >= 1, got shape {tuple(a.shape)}")
            if seqs and a.shape[1] != seqs[0].shape[1]:
                raise ValueError(f"training sequence {c} has {a.shape[1]} columns, sequence 0 has {seqs[0].shape[1]}")
            bad = ~torch.isfinite(a)
            if bad.any():
                r, d = (int(v) for v in bad.nonzero()[0])
                raise ValueError(f"training sequence {c} has a non-finite value at row {r}, column {d}")
            seqs.append(a)
        offs = [int(o) for o in offsets]
        if not offs or len(set(offs)) != len(offs) or any(o != v for o, v in zip(offs, offsets, strict=True)):
            raise ValueError(f"offsets must be distinct integers, at least one, got {list(offsets)}")
        ow = [1.0] * len(offs) if offset_weights is None else [float(w) for w in offset_weights]
        if len(ow) != len(offs) or not all(math.isfinite(w) and w > 0 for w in ow):
            raise ValueError(f"offset_weights must be {len(offs)} positive numbers, got {offset_weights!r}")
        if isinstance(neighbours, bool) or not isinstance(neighbours, int) or neighbours < 1:
            raise ValueError(f"neighbours must be a positive integer, got {neighbours!r}")
        if not (isinstance(bandwidth, (int, float)) and math.isfinite(bandwidth) and bandwidth > 0):
            raise ValueError(f"bandwidth must be a positive number, got {bandwidth!r}")
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.offsets, self.offset_weights = offs, ow
        self.neighbours, self.bandwidth, self.stride = neighbours, float(bandwidth), stride
        P = torch.cat(seqs)
        self.num_columns = P.shape[1]
        if scale is None:
            sd = P.std(0) if P.shape[0] > 1 else torch.ones(P.shape[1], dtype=P.dtype)
            scale = sd.clamp_min(max(0.01 * float(sd.max()), 1e-12))
        scale = torch.as_tensor(np.asarray(scale, dtype=np.float64))
        if scale.shape != (self.num_columns,) or not (torch.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError(f"scale must be {self.num_columns} positive finite numbers")
        self.scale = scale
        self._P = P / scale  # scaled particle rows (all frames)
        starts = np.cumsum([0] + [s.shape[0] for s in seqs])
        seq_of = np.concatenate([np.full(s.shape[0], c) for c, s in enumerate(seqs)])
        frame_of = np.concatenate([np.arange(s.shape[0]) for s in seqs])
        centres = np.concatenate([np.arange(0, s.shape[0], stride) + starts[c] for c, s in enumerate(seqs)])
        self.centres = torch.as_tensor(centres)
        self.sequence_of = torch.as_tensor(seq_of[centres])
        self.frame_of = torch.as_tensor(frame_of[centres])
        self.num_particles = int(centres.size)
        lengths = np.array([s.shape[0] for s in seqs])[seq_of[centres]]
        # per offset: the particle row j + o (0 where it leaves the sequence) and whether it stays inside
        self._rows, self._valid = [], []
        for o in offs:
            j = frame_of[centres] + o
            ok = (j >= 0) & (j < lengths)
            self._rows.append(torch.as_tensor(np.where(ok, centres + o, 0)))
            self._valid.append(torch.as_tensor(ok))
        self._P2 = self._P * self._P

    # ------------------------------------------------------------------ queries
    def _check_query(self, Y: Any, observed: Any, target: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        Yt = torch.as_tensor(np.asarray(Y, dtype=np.float64))
        if Yt.ndim != 2 or Yt.shape[1] != self.num_columns or Yt.shape[0] < 1:
            raise ValueError(f"Y must be (T, {self.num_columns}) with T >= 1, got {tuple(Yt.shape)}")
        m = torch.as_tensor(np.asarray(observed))
        if m.dtype != torch.bool or m.shape != Yt.shape:
            raise ValueError(f"observed must be a boolean mask of Y's shape {tuple(Yt.shape)}, got {m.dtype} "
                             f"{tuple(m.shape)}")
        bad = m & ~torch.isfinite(Yt)
        if bad.any():
            r, d = (int(v) for v in bad.nonzero()[0])
            raise ValueError(f"Y has a non-finite value at frame {r}, column {d}, where observed is True "
                             "(mark missing entries as not observed)")
        idx = _as_index(target, self.num_columns, "target")
        return torch.where(m, Yt, torch.zeros(())), m, idx

    def distances(self, Y: Any, observed: Any, *, target: Any = None, target_weight: float = 1.0,
                  rows: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``d2`` (R, num_particles) of the query frames ``rows`` (default all T) to every particle (inf
        where a particle cannot be compared: its window leaves its sequence) and (R,) whether anything is
        observed in each frame's window. Arguments as :meth:`predict` (``target``: the columns that
        ``target_weight`` weighs; None: none)."""
        Yq, m, idx = self._check_query(Y, observed, [0] if target is None else target)
        if target is None:
            idx = idx[:0]
        return self._distances(Yq, m, idx, target_weight, self._rows_of(rows, Yq.shape[0]))

    @staticmethod
    def _rows_of(rows: Any, T: int) -> torch.Tensor:
        r = torch.arange(T) if rows is None else torch.as_tensor(np.asarray(rows), dtype=torch.int64).reshape(-1)
        if r.numel() and (int(r.min()) < 0 or int(r.max()) >= T):
            raise ValueError(f"rows must lie in 0..{T - 1}")
        return r

    def _distances(self, Yq: torch.Tensor, m: torch.Tensor, idx: torch.Tensor, target_weight: float,
                   r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not (math.isfinite(target_weight) and target_weight >= 0):
            raise ValueError(f"target_weight must be a number >= 0, got {target_weight!r}")
        T = Yq.shape[0]
        cw = torch.ones(self.num_columns, dtype=torch.float64)
        cw[idx] = target_weight
        y = Yq / self.scale
        d2 = torch.zeros(r.numel(), self.num_particles, dtype=torch.float64)
        informed = torch.zeros(r.numel(), dtype=torch.bool)
        for o, om, prow, ok in zip(self.offsets, self.offset_weights, self._rows, self._valid, strict=True):
            q = r + o
            inside = (q >= 0) & (q < T)
            if not inside.any():
                continue
            qc = q.clamp(0, T - 1)
            w = (m[qc].to(torch.float64) * cw) * inside[:, None].to(torch.float64) * om  # (R, D)
            informed |= (w > 0).any(1)
            yo = y[qc]
            # against every frame, then the particles' rows j + o (no copy of the particle rows per offset)
            cross = ((w * yo) @ self._P.T)[:, prow]
            norm = (w @ self._P2.T)[:, prow]
            term = ((w * yo * yo).sum(1, keepdim=True) - 2 * cross + norm).clamp_min(0)
            blocked = inside[:, None] & ~ok[None, :]
            d2 = torch.where(blocked, torch.full_like(d2, math.inf), d2 + term)
        return d2, informed

    def predict(self, Y: Any, observed: Any, target: Any, *, target_weight: float = 1.0, rows: Any = None,
                bridge: bool = False, chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
        """The mixture's mean and variance of the ``target`` columns at every query frame.

        Parameters
        ----------
        Y
            (T, D) the query sequence, in the training sequences' units; entries where ``observed`` is
            False are ignored (NaN allowed there).
        observed
            (T, D) bool, True where ``Y`` is observed.
        target
            The columns to predict (indices or a slice), e.g. a hidden leaf's.
        target_weight
            ``c_d`` of the target columns where they are observed (at other frames, or at the frame
            itself); 0 ignores them.
        rows
            The query frames to predict (default all).
        bridge
            Add to the mean, inside every run of frames whose target columns are not all observed, the
            residual of the observed target at the run's ends (observed minus the mixture's mean there,
            the target hidden at that frame), linearly interpolated over the run (held where only one end
            is inside the sequence): the mixture's mean, pinned to what is seen before and after the gap.
        chunk
            Frames per block (memory ``O(chunk * num_particles)``).

        Returns
        -------
        mean, var : Tensor (R, len(target))
            In ``Y``'s units (float64).

        Raises
        ------
        ValueError
            Shapes that do not match, a non-boolean mask, a non-finite value where ``observed`` is True.
        """
        Yq, m, idx = self._check_query(Y, observed, target)
        r_all = self._rows_of(rows, m.shape[0])
        mu, var = self._mixture(Yq, m, idx, target_weight, r_all, chunk)
        if bridge:
            mu = mu + self._bridge(Yq, m, idx, target_weight, r_all)
        return mu, var

    def _bridge(self, Yq: torch.Tensor, m: torch.Tensor, idx: torch.Tensor, target_weight: float,
                r_all: torch.Tensor) -> torch.Tensor:
        """The interpolated end residuals (R, len(target)) of :meth:`predict`'s ``bridge``."""
        T = m.shape[0]
        seen = m[:, idx].all(1).numpy()
        corr = torch.zeros(r_all.numel(), idx.numel(), dtype=torch.float64)
        residual: dict[int, torch.Tensor] = {}

        def end_residual(e: int) -> torch.Tensor:
            if e not in residual:
                me = m.clone()
                me[e, idx] = False
                mu_e, _ = self._mixture(Yq, me, idx, target_weight, torch.tensor([e]), 1)
                residual[e] = Yq[e, idx] - mu_e[0]
            return residual[e]

        t = 0
        want = r_all.numpy()
        while t < T:
            if seen[t]:
                t += 1
                continue
            a = t
            while t < T and not seen[t]:
                t += 1
            b = t  # the run [a, b)
            sel = np.flatnonzero((want >= a) & (want < b))
            if sel.size == 0:
                continue
            left = end_residual(a - 1) if a > 0 else None
            right = end_residual(b) if b < T else None
            lam = torch.as_tensor((want[sel] - (a - 1)) / (b - (a - 1)), dtype=torch.float64)[:, None]
            if left is not None and right is not None:
                c = (1 - lam) * left + lam * right
            elif left is not None or right is not None:
                one = left if left is not None else right
                assert one is not None
                c = one.expand(sel.size, -1)
            else:
                continue
            corr[torch.as_tensor(sel)] = c
        return corr

    def _mixture(self, Yq: torch.Tensor, m: torch.Tensor, idx: torch.Tensor, target_weight: float,
                 r_all: torch.Tensor, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
        scale = self.scale[idx]
        V = self._P[self.centres][:, idx] * scale  # the particles' target values, Y's units
        prior_mean, prior_var = V.mean(0), V.var(0, unbiased=False)
        means, vars_ = [], []
        K = min(self.neighbours, self.num_particles)
        for a in range(0, r_all.numel(), chunk):
            r = r_all[a:a + chunk]
            d2, informed = self._distances(Yq, m, idx, target_weight, r)
            top = torch.topk(d2, K, dim=1, largest=False)
            dk = top.values[:, -1:]
            finite = torch.isfinite(top.values)
            logits = -top.values / (2 * self.bandwidth**2 * dk.clamp_min(1e-12))
            logits = torch.where(finite, logits, torch.full_like(logits, -math.inf))
            w = torch.softmax(logits, dim=1)
            vals = V[top.indices]  # (R, K, d)
            mu = (w[..., None] * vals).sum(1)
            var = (w[..., None] * (vals - mu[:, None]) ** 2).sum(1)
            # nothing observed in the window (every distance 0) or no comparable particle: the prior
            none = ~informed | ~finite.any(1)
            mu = torch.where(none[:, None], prior_mean.expand_as(mu), mu)
            var = torch.where(none[:, None], prior_var.expand_as(var), var)
            means.append(mu)
            vars_.append(var)
        if not means:
            z = torch.zeros(0, idx.numel(), dtype=torch.float64)
            return z, z.clone()
        return torch.cat(means), torch.cat(vars_)
