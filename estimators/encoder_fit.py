"""The dog encoder's path of :func:`~estimators.fitting.fit_to_joints` (``init="encoder"``): the encoder's
latents (and, with the residual head, feature residual) as the frame's start, the rigid transform in closed
form, then ``refine`` iterations beside the multi-start's best starts. The encoder itself and its training:
:mod:`estimators.dog_encoder`."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import torch

from .dog_encoder import DogEncoder
from .simulate import point_parts
from .window_encoder import WindowEncoder

__all__ = ["encoder_fit"]


def _unseen_leaves(fitter: Any, frames: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per leaf (body part) of the layout, (B,) True where the frame has no point of it with positive weight."""
    layout, sk = fitter.body.layout, fitter.body.sk
    P = fitter.w.shape[1]
    pp = point_parts(layout.parts, sk.names, sk.end_site_parents)[:P]
    seen = fitter.w[frames] > 0
    return {leaf: ~seen[:, torch.as_tensor(pp == leaf)].any(1) for leaf in layout.parts}


def _best_head(fitter: Any, decoder: Any, heads: dict[str, torch.Tensor], a: torch.Tensor, w: torch.Tensor
               ) -> dict[str, torch.Tensor]:
    """The latents (B, q) of the head (of K, latents (B, K, q)) whose decoded pose fits the frame best: the
    robust data term after the closed-form re-alignment (the multi-start's choice among its candidates)."""
    z = {k: v.to(fitter.dtype) for k, v in heads.items()}
    B, K = next(iter(z.values())).shape[:2]
    if K == 1:
        return {k: v[:, 0] for k, v in z.items()}
    flat = {k: v.reshape(B * K, -1) for k, v in z.items()}
    if "residual" in decoder.dims and "residual" not in flat:
        flat["residual"] = torch.zeros(B * K, decoder.num_columns, dtype=fitter.dtype)
    with torch.no_grad():
        q = fitter.body.points(decoder.features({k: flat[k] for k in decoder.dims})) @ fitter.U.T
        _, _, data = fitter._realign(a, w, q, torch.arange(B * K).reshape(B, K))
    best = data.argmin(1)
    return {k: v[torch.arange(B), best] for k, v in z.items()}


def _ensemble(fitter: Any, decoder: Any, zs: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The members' outputs ``zs`` (each {group: (B, q)}) as one: the first member's latents with the feature
    residual that makes the decoded features the members' mean (standardised units). A decoder without a
    residual (``FitOptions.residual=0``) cannot hold the mean: the first member's outputs alone."""
    first = zs[0]
    if "residual" not in decoder.dims:
        return first
    B = next(iter(first.values())).shape[0]

    def full(z: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: z[k].to(fitter.dtype) if k in z else torch.zeros(B, decoder.num_columns, dtype=fitter.dtype)
                for k in decoder.dims}

    with torch.no_grad():
        F = torch.stack([decoder.features(full(z)) for z in zs])  # (members, B, D)
        out = full(first)
        out["residual"] = out["residual"] + (F.mean(0) - F[0]) / decoder._scale.to(F.dtype)
    return {k: v for k, v in out.items() if k in first or k == "residual"}


def _unseen_columns(decoder: Any, unseen: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, D) True at the feature columns of the leaves that have no visible point in the frame (``unseen``:
    :func:`_unseen_leaves`)."""
    mask = torch.zeros(next(iter(unseen.values())).numel(), decoder.num_columns, dtype=torch.bool)
    for leaf, rows in unseen.items():
        if leaf in decoder.model.spec.leaves:
            mask[rows.nonzero()[:, 0][:, None], decoder.model.leaf_columns(leaf)[None, :]] = True
    return mask


def _keep_unseen(fitter: Any, decoder: Any, frames: torch.Tensor, unseen_leaves: dict[str, torch.Tensor], H: int,
                 start: Any, new: Any, residual: bool) -> Any:
    """The refined hypotheses ``new`` (``H`` per frame, the encoder's first) with the encoder's start
    ``start`` kept for every leaf without a visible point: its latent and, with the ``residual`` head, its
    feature columns. Trained on the decoded pose, the encoder's is the network's estimate of the unseen part,
    where the refinement only pulls it to the prior's mode. The objective is re-evaluated."""
    from .fit_problem import StageProblem
    from .fit_state import Hypotheses

    B = frames.numel()
    own = torch.arange(B * H) % H == 0  # the encoder's rows
    unseen = {k: v.repeat_interleave(H) & own for k, v in unseen_leaves.items()}
    lat = {k: torch.where(unseen[k][:, None], start.latents[k], v) if k in unseen else v
           for k, v in new.latents.items()}
    if residual and "residual" in lat:
        cols = _unseen_columns(decoder, unseen_leaves).repeat_interleave(H, 0) & own[:, None]
        lat["residual"] = torch.where(cols, start.latents["residual"], lat["residual"])
    data_rows = frames.repeat_interleave(H)
    with torch.no_grad():
        p2 = StageProblem(fitter, decoder, data_rows, new.rotation)
        f2 = p2(p2.pack(lat, new.translation), torch.arange(B * H))
    return Hypotheses(lat, new.rotation, new.translation, f2)


def _decoded_start(fitter: Any, decoder: Any, frames: torch.Tensor, z: dict[str, torch.Tensor], objective: bool
                   ) -> tuple:
    """The encoder's latents ``z`` of ``frames`` decoded: their :class:`~estimators.fit_state.Hypotheses` (the
    rigid transform by the robust re-alignment, the objective at the nearest training frame's reference; NaN
    without ``objective``), that reference, the features, the pose (local rotations, root) and the points in
    the model frame."""
    from .fit_problem import StageProblem
    from .fit_state import Hypotheses

    a, w = fitter.y[frames], fitter.w[frames]
    ref = decoder.nearest_training(z) if objective and hasattr(decoder, "nearest_training") else None
    if objective:
        decoder.set_reference(z, ref)
    rows = torch.arange(frames.numel())
    with torch.no_grad():
        F = decoder.features(z)
        pose = fitter.body.pose(F)
        pts = fitter.body.points_of_pose(*pose)
        R, t, _ = fitter._realign(a, w, pts @ fitter.U.T, rows[:, None])
        R, t = R[:, 0] @ fitter.U, t[:, 0]
        f = (StageProblem(fitter, decoder, frames, R).objective(z, R, t, rows, features=F, points=pts) if objective
             else torch.full((frames.numel(),), float("nan"), dtype=fitter.dtype))
    return Hypotheses(z, R, t, f), ref, F, pose, pts


def encoder_fit(fitter: Any, decoder: Any, enc: DogEncoder | WindowEncoder, frames: torch.Tensor, refine: int, progress: bool,
                timings: dict[str, float], keep_unseen: bool = True) -> Any:
    """The encoder path of :func:`~estimators.fitting.fit_to_joints`: latents from the encoder, the rigid
    transform in closed form (the multi-start's robust re-alignment), then ``refine`` iterations of the
    all-latent stage. With ``encoder_starts = P > 0`` (fit option) the ``P`` best starts of the multi-start's
    search are refined beside the encoder's and the ``1 + P`` hypotheses of a frame are combined as in the
    multi-start (``combine``). Returns the :class:`~estimators.fit_state.FrameFits` of the fitted frames
    (start index -1: the encoder's start)."""
    from .fit_state import FrameFits, Hypotheses

    t0 = time.perf_counter()
    opt = fitter.opt
    B = frames.numel()
    P = min(int(opt.encoder_starts), int(opt.starts)) if refine > 0 else 0
    a, w = fitter.y[frames], fitter.w[frames]
    if isinstance(enc, DogEncoder) and enc.members and opt.encoder_members != 1:
        every = enc.member_clip_heads(fitter.y, fitter.w, frames, fitter.u, fitter.U, fitter.sigma, opt.loss,
                                      opt.loss_scale, opt.encoder_members)
        z = _ensemble(fitter, decoder, [_best_head(fitter, decoder, h, a, w) for h in every])
    else:
        heads = enc.clip_heads(fitter.y, fitter.w, frames, fitter.u, fitter.U, fitter.sigma, opt.loss, opt.loss_scale)
        z = _best_head(fitter, decoder, heads, a, w)
    enc_residual = "residual" in z
    unseen = _unseen_leaves(fitter, frames) if refine > 0 else {}  # the refinement's (not the encoder alone's)
    mode = opt.encoder_residual
    if mode == "auto":
        mode = "all" if isinstance(enc, DogEncoder) and enc.legacy else "unseen"
    if enc_residual and refine > 0 and mode != "all":  # the refinement's start (FitOptions)
        keep = (_unseen_columns(decoder, unseen) if mode == "unseen"
                else torch.zeros(z["residual"].shape, dtype=torch.bool))
        z["residual"] = torch.where(keep, z["residual"], torch.zeros((), dtype=z["residual"].dtype))
    if "residual" in decoder.dims and "residual" not in z:
        z["residual"] = torch.zeros(B, decoder.num_columns, dtype=fitter.dtype)
    z = {k: z[k] for k in decoder.dims}
    report = bool(opt.report_objective) or refine > 0  # the refinement minimises it
    state, ref, F, pose, pts = _decoded_start(fitter, decoder, frames, z, report)
    pool = torch.full((B,), -1, dtype=torch.int64)
    timings["encoder"] = timings.get("encoder", 0.0) + time.perf_counter() - t0
    if refine <= 0:
        best = replace(state, objective=state.finite_objective()) if report else state  # NaN: not computed
        return FrameFits(best, pool, decoder, None, features=F, points=pts, pose=pose)
    H = 1 + P
    if P:
        t2 = time.perf_counter()
        pick, Rp, tp = fitter.select_starts(decoder, frames, None)  # sorted best first
        pick, Rp, tp = pick[:, :P], Rp[:, :P], tp[:, :P]
        zp = {k: v.to(fitter.dtype) for k, v in decoder.pool_latents(pick.reshape(-1)).items()}

        def rows_of(e: torch.Tensor, s: torch.Tensor) -> torch.Tensor:  # frame-major: the encoder's row first
            return torch.cat([e[:, None], s.reshape(B, P, *e.shape[1:])], 1).reshape(B * H, *e.shape[1:])

        f = state.objective
        state = Hypotheses({k: rows_of(v, zp[k]) for k, v in z.items()}, rows_of(state.rotation, Rp),
                           rows_of(state.translation, tp), rows_of(f, torch.zeros(B * P, dtype=f.dtype)))
        if ref is not None:
            ref = {n: rows_of(v, pick) for n, v in ref.items()}
        pool = rows_of(pool, pick)
        timings["starts"] = timings.get("starts", 0.0) + time.perf_counter() - t2
    t1 = time.perf_counter()
    data_rows = frames.repeat_interleave(H)
    run = fitter.run_stage(decoder, state, data_rows, refine, "fine", progress, ref)
    new = run.hypotheses
    if keep_unseen:
        new = _keep_unseen(fitter, decoder, frames, unseen, H, state, new, enc_residual)
        state = new.where(torch.isfinite(new.objective), state)
    else:
        state = new.where(torch.isfinite(new.objective) & (new.objective <= state.objective), state)
    timings["fine"] = timings.get("fine", 0.0) + time.perf_counter() - t1
    timings["fine_row_evals"] = timings.get("fine_row_evals", 0.0) + run.evaluations / max(1, B)
    state = Hypotheses(state.latents, state.rotation, state.translation, state.finite_objective())
    if H == 1:
        return FrameFits(state, pool, decoder, None)
    from .fitting import _combine

    fs = state.objective.reshape(B, H)
    best = fs.argmin(1)
    sel = torch.arange(B) * H + best
    combined = _combine(fitter, decoder, state, pool, frames)
    return FrameFits(state.take(sel), pool[sel], decoder, combined)
