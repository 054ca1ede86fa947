"""A hidden leg over time in the whole-clip fit: targets for a hidden leaf's features from the temporal
particle conditional (:class:`hgplvm.temporal.TemporalConditional`) of the training clips.

``SequenceOptions(hidden_prior=HiddenLeafPrior.from_clips(model, clips))`` (:mod:`estimators.sequence`).
A leaf is hidden in a frame where no point of positive weight depends on it (the fitting code's hidden
leaves). The conditional's particles are the training clips' frames at the fit's frame rate, each row the
heading-frame points of the pose (``match="points"``: metres, joints and end sites) or its feature columns
(``match="features"``), followed by its feature columns (the targets). The query is the clip's fit
(decoded features and points of its latents): the points (or features) of every part that is not hidden,
and the hidden leaf's own features where it is seen (before and after the gap; ``bridge`` pins the
mixture's mean to them). The conditional gives the hidden leaf's feature mean at its hidden frames; then

- ``mode="penalty"``: the window objective adds, per frame and hidden leaf,
  ``0.5 * weight * sum_d ((f_d(z) - mu_d) / s_d)^2`` (``f(z)`` the decoded features, ``s_d`` the training
  frames' standard deviation of the column); the targets come from the start (the per-frame fit);
- ``mode="replace"``: after the windows, the hidden leaf's feature columns are set to the targets computed
  from the whole-clip fit itself, through the decoder's feature residual (``FitOptions.residual > 0``).

``replace_fraction`` generalises the second step: after the windows (either mode), the hidden columns move
that fraction of the way to the targets computed from the fit. By default 1 for ``"replace"`` and **0.5 for
``"penalty"``**: the penalty's fit followed by a half step to the targets recomputed from it. Chosen on
windows of held-out training clips (session 8; bench/RESULTS.md "Session 8"): on the 16 windows of the
8 clips a model was trained without, hidden leg (seeds 100 / 101) 34.7 / 37.5 mm with the penalty alone,
33.4 / 36.4 at 0.3, **32.9 / 36.3 at 0.5**, 32.8 / 36.8 at 0.7, 33.5 / 38.6 at 1; all and visible within
0.2 mm, acceleration +0.1 mm/frame^2. The two estimates (the penalty's compromise and the conditional's
targets from the fitted body) err in partly different directions; the mean of two separate fits (penalty;
replace) was 32.0 / 36.1 at twice the cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from hgplvm.temporal import TemporalConditional
from skeleton import forward_kinematics

__all__ = ["HiddenLeafPrior", "clip_feature_sequences", "feature_penalty"]

MODES = ("penalty", "replace")
MATCHES = ("points", "features")


def clip_feature_sequences(layout: Any, motions: Sequence[Any], fps: float = 30.0) -> list[np.ndarray]:
    """Each clip's feature rows (``layout.to_features``) resampled to ``fps`` by an integer step: one
    training sequence per clip, so that no window of the conditional crosses from one clip into another."""
    out = []
    for m in motions:
        step = max(1, int(round(m.fps / fps)))
        if abs(m.fps / step - fps) > 1e-3 * fps:
            raise ValueError(f"clip {m.name!r} at {m.fps:g} fps cannot be resampled to {fps:g} fps by a step")
        out.append(np.asarray(layout.to_features(m.subsample(step))[0], dtype=np.float64))
    return out


def _points(layout: Any, F: torch.Tensor) -> torch.Tensor:
    """(T, (J + E) * 3) heading-frame points (metres) of feature rows ``F`` (T, D)."""
    R, root = layout.from_features(F.double())
    return forward_kinematics(layout.skeleton, R, root, include_end_sites=True).reshape(F.shape[0], -1)


class HiddenLeafPrior:
    """Targets for hidden leaves in the whole-clip fit (module docstring).

    Parameters
    ----------
    conditional
        A :class:`~hgplvm.temporal.TemporalConditional` whose rows are ``[match columns | features]`` of
        training clips at the fit's frame rate (:meth:`from_clips` builds one).
    match
        ``"points"`` or ``"features"``: what the first columns of the conditional's rows are.
    mode
        ``"penalty"`` (default) or ``"replace"`` (module docstring).
    weight
        The penalty's weight (> 0; ``mode="penalty"``). 10 (session 5's choice) holds on windows of held-out
        training clips (a model trained without them: 8 clips, 16 windows, 2 seeds; 1 / 3 / 10 / 30 measured);
        windows of clips the model was trained on favour 1, a biased choice (bench/RESULTS.md, "session 7").
    replace_fraction
        In [0, 1]: how far the hidden columns move to the targets after the windows (module docstring);
        None: 1 for ``mode="replace"``, 0.5 for ``mode="penalty"`` (0: the penalty alone, before session 8).
    bridge, target_weight
        :meth:`TemporalConditional.predict`'s.
    leaves
        The leaves that get targets (default: every leaf of the model).
    """

    def __init__(self, conditional: TemporalConditional, *, match: str = "points", mode: str = "penalty",
                 weight: float = 10.0, bridge: bool = True, target_weight: float = 1.0,
                 leaves: Sequence[str] | None = None, replace_fraction: float | None = None) -> None:
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight > 0):
            raise ValueError(f"weight must be a positive number, got {weight!r}")
        if replace_fraction is not None and not (isinstance(replace_fraction, (int, float))
                                                 and 0.0 <= replace_fraction <= 1.0):
            raise ValueError(f"replace_fraction must be a number in [0, 1] or None, got {replace_fraction!r}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if match not in MATCHES:
            raise ValueError(f"match must be one of {MATCHES}, got {match!r}")
        self.conditional, self.weight, self.mode, self.match = conditional, float(weight), mode, match
        self.bridge, self.target_weight = bool(bridge), float(target_weight)
        self.leaves = None if leaves is None else tuple(leaves)
        self.replace_fraction = float(replace_fraction if replace_fraction is not None
                                      else (1.0 if mode == "replace" else 0.5))

    @classmethod
    def from_clips(cls, model: Any, motions: Sequence[Any], *, fps: float = 30.0, match: str = "points",
                   offsets: Sequence[int] = (-12, -6, -3, 0, 3, 6, 12), neighbours: int = 10, bandwidth: float = 0.5,
                   stride: int = 1, **kw: Any) -> HiddenLeafPrior:
        """The conditional on ``motions`` (training clips, :class:`skeleton.Motion`) in ``model``'s layout.
        The defaults (with ``mode="penalty"``, ``weight=10``) were chosen on windows of training clips
        (bench/RESULTS.md, "the hidden leg over time"; the weight rechecked on held-out clips in session 7)."""
        if match not in MATCHES:
            raise ValueError(f"match must be one of {MATCHES}, got {match!r}")
        seqs = []
        for F in clip_feature_sequences(model.layout, motions, fps):
            Ft = torch.as_tensor(F)
            with torch.no_grad():
                first = _points(model.layout, Ft) if match == "points" else Ft
            seqs.append(torch.cat([first, Ft], 1).numpy())
        tc = TemporalConditional(seqs, offsets=offsets, neighbours=neighbours, bandwidth=bandwidth, stride=stride)
        return cls(tc, match=match, **kw)

    def __repr__(self) -> str:
        c = self.conditional
        return (f"HiddenLeafPrior(match={self.match!r}, mode={self.mode!r}, weight={self.weight:g}, "
                f"replace_fraction={self.replace_fraction:g}, bridge={self.bridge}, offsets={c.offsets}, particles={c.num_particles}, "
                f"neighbours={c.neighbours}, bandwidth={c.bandwidth:g})")

    # ------------------------------------------------------------------ targets
    def targets(self, model: Any, features: torch.Tensor, hidden: torch.Tensor,
                point_leaves: torch.Tensor | None = None) -> dict[str, Any]:
        """Per hidden leaf: its frames, feature columns and target means.

        Parameters
        ----------
        model
            The :class:`~estimators.dog.DogModel` (its H-GPLVM's leaves and their columns).
        features
            (T, D) the clip's fitted features (layout units).
        hidden
            (T, L) bool: the leaves (``model.prior.spec.leaves`` order) hidden in each frame.
        point_leaves
            (P, L) bool: the points (joints, then end sites; P <= J + E) that move with each leaf
            (``match="points"``; points beyond P are not compared).

        Returns
        -------
        dict leaf -> (frames (n,) int64, columns (d,) int64, mean (n, d) float64)
        """
        prior = model.prior
        leaves = list(prior.spec.leaves)
        F = torch.as_tensor(features).detach().double()
        T, D = F.shape
        hidden = torch.as_tensor(hidden)
        if hidden.shape != (T, len(leaves)):
            raise ValueError(f"hidden must be ({T}, {len(leaves)}), got {tuple(hidden.shape)}")
        cols = {leaf: torch.as_tensor(prior.leaf_columns(leaf), dtype=torch.int64) for leaf in leaves}
        if self.match == "points":
            with torch.no_grad():
                first = _points(model.layout, F)
            if point_leaves is None:
                raise ValueError("match='points' needs point_leaves (which points move with each leaf)")
            pl = torch.as_tensor(point_leaves).to(torch.float64)
            seen = (hidden.to(torch.float64) @ pl.T) == 0  # (T, P): moves with no hidden leaf
            obs_first = torch.zeros(T, first.shape[1] // 3, dtype=torch.bool)
            obs_first[:, :seen.shape[1]] = seen
            obs_first = obs_first.repeat_interleave(3, dim=1)
        else:
            first = F
            obs_first = torch.ones(T, D, dtype=torch.bool)
            for k, leaf in enumerate(leaves):
                obs_first[hidden[:, k].nonzero()[:, 0][:, None], cols[leaf][None, :]] = False
        Q = torch.cat([first, F], 1)
        n0 = first.shape[1]
        if Q.shape[1] != self.conditional.num_columns:
            raise ValueError(f"the conditional has {self.conditional.num_columns} columns, this model's query "
                             f"{Q.shape[1]} (built for another model or match?)")
        out = {}
        for k, leaf in enumerate(leaves):
            if self.leaves is not None and leaf not in self.leaves:
                continue
            rows = hidden[:, k].nonzero()[:, 0]
            if rows.numel() == 0:
                continue
            obs = torch.zeros(Q.shape, dtype=torch.bool)
            obs[:, :n0] = obs_first
            obs[:, n0 + cols[leaf]] = ~hidden[:, k][:, None]  # the leaf's own features where it is seen
            mu, _ = self.conditional.predict(Q, obs, n0 + cols[leaf], rows=rows, bridge=self.bridge,
                                             target_weight=self.target_weight)
            out[leaf] = (rows, cols[leaf], mu)
        return out

    def _targets_of_fit(self, model: Any, fitter: Any, dec: Any, z: dict[str, torch.Tensor]):
        """The decoded features (T, D) of latents ``z`` and the targets from them (``fitter``: the
        :class:`~estimators.fit_problem.Fitter` of the clip, its weights say what is hidden)."""
        prior = model.prior
        leaf_cols = [prior.leaf_columns(n) for n in prior.spec.leaves]
        with torch.no_grad():
            hid = fitter.hidden_leaves(leaf_cols, torch.arange(fitter.w.shape[0]))
            F = dec.features(z)
            pl = torch.stack([fitter.column_points()[c].any(0) for c in leaf_cols], 1)  # (P, L)
            return F, self.targets(model, F, hid, pl)

    # ------------------------------------------------------------------ hooks of estimators.sequence
    def penalty_for(self, model: Any, fitter: Any, dec: Any, z: dict[str, torch.Tensor]):
        """``mode="penalty"``: the window objective's extra term ``(features (B, D), frames (B,)) -> (B,)``
        with targets from the latents ``z`` of the whole clip (the start); None for ``mode="replace"``."""
        if self.mode != "penalty":
            return None
        F, tg = self._targets_of_fit(model, fitter, dec, z)
        return self.penalty(tg, F.shape[0], fitter.dtype, F.shape[1])

    def replace(self, model: Any, fitter: Any, dec: Any, z: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Latents ``z`` (the whole clip's fit) whose feature residual moves every hidden leaf's columns
        ``replace_fraction`` of the way to the targets computed from that fit (``z`` itself when it is 0)."""
        if self.replace_fraction == 0.0:
            return z
        if "residual" not in z:
            raise ValueError(f"HiddenLeafPrior(mode={self.mode!r}, replace_fraction={self.replace_fraction:g}) "
                             "needs the decoder's feature residual (FitOptions.residual > 0 with free='all')")
        F, tg = self._targets_of_fit(model, fitter, dec, z)
        out = dict(z)
        res = z["residual"].clone()
        scale = model.prior.Y_scale.to(res.dtype)
        for rows, cols, mu in tg.values():
            delta = self.replace_fraction * (mu.to(res.dtype) - F[rows][:, cols].to(res.dtype)) / scale[cols]
            res[rows[:, None], cols[None, :]] += delta
        out["residual"] = res
        return out

    def penalty(self, targets: dict[str, Any], T: int, dtype: torch.dtype, num_features: int):
        """A function ``(features (B, D), frames (B,)) -> (B,)`` of the penalty for ``targets``
        (:meth:`targets`) of a clip of ``T`` frames; ``num_features`` = D (the conditional's last columns).
        Its attribute ``residuals(features, frames)`` gives the penalty as ``0.5 |r|^2`` per row: the
        columns (n,), the residuals ``r`` (B, n) and ``dr / dfeatures[:, columns]`` (B, n) (the
        Gauss-Newton solver's, :mod:`estimators.sequence_lm`)."""
        return feature_penalty(targets, T, dtype, self.conditional.scale[-num_features:], self.weight)


def feature_penalty(targets: dict[str, Any], T: int, dtype: torch.dtype, scale: torch.Tensor, weight: float):
    """``(features (B, D), frames (B,)) -> (B,)``: ``0.5 * weight * sum_d ((f_d - mu_d) / scale_d)^2`` over
    each target's columns at its frames (``targets``: leaf -> (frames, columns, means), as
    :meth:`HiddenLeafPrior.targets`; ``scale`` (D,) the columns' scales). Its attribute
    ``residuals(features, frames)`` gives the penalty as ``0.5 |r|^2`` per row: the columns (n,), the
    residuals ``r`` (B, n) and ``dr / dfeatures[:, columns]`` (B, n) (the Gauss-Newton solver's,
    :mod:`estimators.sequence_lm`)."""
    scale = torch.as_tensor(scale).to(dtype)
    parts = []
    for rows, cols, mu in targets.values():
        full = torch.zeros(T, cols.numel(), dtype=dtype)
        on = torch.zeros(T, dtype=dtype)
        full[rows] = mu.to(dtype)
        on[rows] = 1.0
        parts.append((cols, full, on, 1.0 / scale[cols]))
    w = 0.5 * weight

    def fn(f: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        total = torch.zeros(f.shape[0], dtype=f.dtype)
        for cols, full, on, inv in parts:
            r = (f[:, cols] - full[frames].to(f.dtype)) * inv.to(f.dtype)
            total = total + w * on[frames].to(f.dtype) * (r * r).sum(-1)
        return total

    def residuals(f: torch.Tensor, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cols = [p[0] for p in parts]
        if not cols:
            return torch.zeros(0, dtype=torch.int64), f.new_zeros(f.shape[0], 0), f.new_zeros(f.shape[0], 0)
        sc = [(weight * on[frames].to(f.dtype))[:, None].sqrt() * inv.to(f.dtype) for _, _, on, inv in parts]
        r = [s_ * (f[:, c] - full[frames].to(f.dtype)) for s_, (c, full, _, _) in zip(sc, parts, strict=True)]
        return torch.cat(cols), torch.cat(r, 1), torch.cat(sc, 1)

    fn.residuals = residuals  # type: ignore[attr-defined]
    return fn
