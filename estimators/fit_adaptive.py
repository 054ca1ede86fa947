"""The adaptive pass of :func:`estimators.fitting.fit_to_joints` (``FitOptions.adaptive_sigma``,
``adaptive_axes``): the data term's noise scale, and its per-camera-axis ratio, estimated from the first
pass's robust residuals, and the extra iterations of the last stage with it."""

from __future__ import annotations

import copy

import torch

from .decoding import Decoder, PoolDecoder
from .fit_options import FitOptions
from .fit_problem import Fitter
from .fit_state import Hypotheses

__all__ = ["AXES_TOLERANCE", "CHI3_MEDIAN", "NORMAL_MAD", "adaptive_iterations", "adaptive_stage", "data_sigma"]

#: median of the distance ``|e|`` of a 3D isotropic Gaussian ``e`` with unit per-axis deviation (chi, 3 dof)
CHI3_MEDIAN = 1.5382
#: median of ``|e|`` for a 1D Gaussian ``e`` of unit deviation (the normal's MAD)
NORMAL_MAD = 0.67449
#: ``FitOptions.adaptive_axes``: the per-axis pass runs (at an untightened level) only where the estimated
#: ratio of the axes' scales differs from ``sigma``'s by more than this factor (max / min of the ratios)
AXES_TOLERANCE = 1.2


def data_sigma(fitter: Fitter, dec: Decoder, state: Hypotheses, rows: torch.Tensor, H: int) -> torch.Tensor:
    """``sigma'`` (3,) of ``FitOptions.adaptive_sigma``: the fitter's sigma scaled by ``clip(adaptive_sigma *
    s / mean(sigma), 0.1, 1)``, ``s`` the robust per-axis scale (median distance / :data:`CHI3_MEDIAN`) of the
    residuals of each frame's best hypothesis (``state``: ``B * H`` rows, frame-major) at its points of
    positive weight. With ``adaptive_axes`` the level is the same (``mean(sigma') = mean(sigma) * clip(...)``)
    and the ratio of the camera axes is the residuals' own, ``s_a / mean(s_a)`` with ``s_a`` = median ``|r_a|``
    / :data:`NORMAL_MAD` (sigma's own ratio where an axis has no residual at all)."""
    B = len(state) // H
    best = torch.arange(B) * H + state.finite_objective().reshape(B, H).argmin(1)
    hyp, frames = state.take(best), rows[best]
    with torch.no_grad():
        pts = fitter.body.points(dec.features(hyp.latents)) @ hyp.rotation.transpose(-1, -2) + hyp.translation[:, None]
        d = (pts - fitter.y[frames])[fitter.w[frames] > 0]  # (n, 3) camera-space residuals
    if not d.shape[0]:
        return fitter.sigma.clone()
    s = float(d.norm(dim=-1).median()) / CHI3_MEDIAN
    factor = min(1.0, max(0.1, fitter.opt.adaptive_sigma * s / float(fitter.sigma.mean())))
    sa = d.abs().median(dim=0).values.to(fitter.sigma.dtype) / NORMAL_MAD
    if not fitter.opt.adaptive_axes or not bool((sa > 0).all()):
        return fitter.sigma * factor
    return float(fitter.sigma.mean()) * factor * sa / sa.mean()


def adaptive_iterations(opt: FitOptions, sigma: torch.Tensor, tight: torch.Tensor) -> int:
    """Iterations of the adaptive pass from ``sigma`` (3,) to :func:`data_sigma`'s ``tight`` (3,):
    ``adaptive_iter`` where the level falls (``mean(tight) < mean(sigma)``), ``adaptive_axes_iter`` where only
    the per-axis ratio moves by more than :data:`AXES_TOLERANCE`, else 0."""
    if float(tight.mean()) < float(sigma.mean()) * (1.0 - 1e-9):
        return opt.adaptive_iter
    rel = tight / sigma
    if opt.adaptive_axes and float(rel.max() / rel.min()) > AXES_TOLERANCE:
        return opt.adaptive_axes_iter
    return 0


def adaptive_stage(fitter: Fitter, dec: Decoder, state: Hypotheses, rows: torch.Tensor, H: int,
                    progress: bool) -> tuple[Hypotheses, int]:
    """More iterations of the last stage from every hypothesis with :func:`data_sigma`'s noise scale, as
    many as :func:`adaptive_iterations` says (0: ``state`` unchanged). Returns the hypotheses and the
    objective evaluations."""
    sig = data_sigma(fitter, dec, state, rows, H)
    iters = adaptive_iterations(fitter.opt, fitter.sigma, sig)
    if iters == 0:
        return state, 0
    tight = copy.copy(fitter)
    tight.sigma = sig
    if isinstance(dec, PoolDecoder):
        raise AssertionError("internal error: the adaptive stage needs latents")
    run = tight.run_stage(dec, state, rows, iters, "adaptive", progress)
    return run.hypotheses.where(torch.isfinite(run.hypotheses.objective), state), run.evaluations
