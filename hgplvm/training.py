"""Training by joint MAP of all latents and hyperparameters.

:func:`iter_fit` is a generator yielding a small frozen :class:`FitState` after every optimiser step
(like ``emcee.EnsembleSampler.sample``); :func:`fit` drains it. The best state seen is kept: when a step
produces a non-finite objective, when the generator is closed early, or when the user interrupts
(``KeyboardInterrupt``), the model is restored to its best parameters.

The optimiser minimises the negative log joint *per frame* (better conditioned for L-BFGS); the states
report the *total* log joint (``objective``) and the per-frame value.
"""

from __future__ import annotations

import math
import numbers
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from tqdm.auto import tqdm

from .linalg import NotPositiveDefiniteError

if TYPE_CHECKING:
    from .model import HGPLVM

__all__ = ["FitState", "iter_fit", "fit", "TrainingWarning"]


class TrainingWarning(UserWarning):
    """Training stopped early or was restored to an earlier state."""


@dataclass(frozen=True)
class FitState:
    """One optimiser step.

    Attributes
    ----------
    step : int
        Steps taken so far (1-based).
    objective : float
        Log joint (total over frames) after the step.
    per_frame : float
        ``objective / N``.
    grad_norm : float
        Norm of the gradient of the per-frame objective.
    evaluations : int
        Objective + gradient evaluations so far (line searches make several per step).
    elapsed : float
        Seconds since the start.
    status : str
        "running", or the reason training stopped: "converged", "max_iter", "max_time", "nonfinite".
    """

    step: int
    objective: float
    per_frame: float
    grad_norm: float
    evaluations: int
    elapsed: float
    status: str = "running"


def _check_int(name: str, v: object, low: int) -> None:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")


def _positive(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _snapshot(model: HGPLVM) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _flat_grad(params: list[torch.nn.Parameter]) -> float:
    grads = [p.grad.pow(2).sum() for p in params if p.grad is not None]
    # one device -> host transfer per step (not one per parameter)
    return math.sqrt(float(torch.stack(grads).sum())) if grads else 0.0


def iter_fit(
    model: HGPLVM,
    *,
    max_iter: int = 500,
    optimizer: str = "lbfgs",
    lr: float | None = None,
    tol: float = 1e-7,
    patience: int = 5,
    gtol: float = 1e-6,
    max_time: float | None = None,
    history_size: int = 20,
    train_latents: bool = True,
    progress: bool = False,
) -> Iterator[FitState]:
    """Optimise ``model.log_joint()`` jointly over every parameter, yielding a :class:`FitState` per step.

    Parameters
    ----------
    max_iter : int
        Maximum optimiser steps (an L-BFGS step is one quasi-Newton iteration with a strong-Wolfe line search).
    optimizer : {"lbfgs", "adam"}
    lr : float, optional
        Step size (L-BFGS default 1, Adam default 0.01).
    tol : float
        Stop ("converged") when the per-frame objective changes by less than ``tol * max(1, |f|)`` for
        ``patience`` consecutive steps, or when the gradient norm falls below ``gtol``.
    max_time : float, optional
        Wall-clock budget in seconds.
    history_size : int
        L-BFGS memory. 20 by measurement, which was mixed (differences under 1 %): after 50 iterations from
        the same start on CMU 35 (one node) 20 reached the highest objective at N = 2000, 50 at N = 500 and
        1000, and after 100 iterations on the dog tree (600 frames) 10; 20 beat GPy everywhere and was the
        middle on the dog tree (bench/RESULTS.md, "history size").
    train_latents : bool
        False holds every latent fixed and fits only hyperparameters.
    progress : bool
        Show a tqdm progress bar.
    """
    _check_fit_arguments(max_iter, optimizer, lr, tol, patience, gtol, max_time, history_size)
    params = [p for n, p in model.named_parameters() if train_latents or not n.endswith(".Z")]
    N = model.num_frames
    if optimizer == "lbfgs":
        opt: torch.optim.Optimizer = torch.optim.LBFGS(
            params, lr=1.0 if lr is None else lr, max_iter=1, max_eval=25, history_size=history_size,
            line_search_fn="strong_wolfe", tolerance_grad=0.0, tolerance_change=0.0,
        )
    else:
        opt = torch.optim.Adam(params, lr=0.01 if lr is None else lr)
    obj = _Objective(model, params, opt)
    with torch.no_grad():
        f0 = float(-model.log_joint() / N)
    if not math.isfinite(f0):
        raise ValueError("the objective at the starting point is not finite; check the data and the spec")
    best_f = f0
    best_state = _snapshot(model)
    start = time.perf_counter()
    calm = 0
    prev = f0
    bar = tqdm(total=max_iter, desc="fit", disable=not progress, leave=False)
    status = "max_iter"
    step = 0
    try:
        for step in range(1, max_iter + 1):
            f = obj.step()
            finite = math.isfinite(f) and bool(torch.stack([torch.isfinite(p).all() for p in params]).all())
            if not finite:
                model.load_state_dict(best_state)
                warnings.warn(
                    f"step {step} produced a non-finite objective; restored the best state "
                    f"(objective {-best_f * N:.6g})", TrainingWarning, stacklevel=2,
                )
                status = "nonfinite"
                break
            if f < best_f:
                best_f = f
                best_state = _snapshot(model)
            closure_grad = _flat_grad(params)
            elapsed = time.perf_counter() - start
            bar.update(1)
            bar.set_postfix(objective=f"{-f * N:.5g}")
            change = abs(prev - f)
            calm = calm + 1 if change < tol * max(1.0, abs(f)) else 0
            prev = f
            done = None
            if calm >= patience or closure_grad < gtol:
                done = "converged"
            elif max_time is not None and elapsed > max_time:
                done = "max_time"
            elif step == max_iter:
                done = "max_iter"
            yield FitState(step, -f * N, -f, closure_grad, obj.evals, elapsed, done or "running")
            if done:
                status = done
                break
    except (KeyboardInterrupt, GeneratorExit):
        model.load_state_dict(best_state)
        raise
    finally:
        bar.close()
    if status in ("max_iter", "max_time", "converged") and prev > best_f:
        model.load_state_dict(best_state)
    if max_iter == 0:
        yield FitState(0, -f0 * N, -f0, math.nan, obj.evals, 0.0, "max_iter")


def _check_fit_arguments(max_iter: int, optimizer: str, lr: float | None, tol: float, patience: int, gtol: float,
                         max_time: float | None, history_size: int) -> None:
    _check_int("max_iter", max_iter, 0)
    _check_int("history_size", history_size, 1)
    _check_int("patience", patience, 1)
    if optimizer not in ("lbfgs", "adam"):
        raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
    if lr is not None and not _positive(lr):
        raise ValueError(f"lr must be a positive finite number (or None for the default), got {lr!r}")
    for name, v in (("tol", tol), ("gtol", gtol)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
    if max_time is not None and (isinstance(max_time, bool) or not isinstance(max_time, (int, float))
                                 or math.isnan(max_time) or max_time < 0):
        raise ValueError(f"max_time must be a number of seconds >= 0 (or None), got {max_time!r}")


class _Objective:
    """The per-frame objective ``-log_joint / N`` for the optimiser, and one optimiser step.

    It keeps the last evaluated point, its loss and (in ``p.grad``) its gradient. torch's L-BFGS run one
    step at a time evaluates the closure first at the point where the previous line search ended, and
    the training loop needs the objective there too; both are that last evaluation, so it is reused when
    the parameters are bitwise the same (they are: L-BFGS moves to x + t d by the same operation it
    evaluated)."""

    def __init__(self, model: HGPLVM, params: list[torch.nn.Parameter], opt: torch.optim.Optimizer) -> None:
        self.model, self.params, self.opt = model, params, opt
        self.N = model.num_frames
        self.evals = 0
        self.failed = False
        self.last_x: torch.Tensor | None = None
        self.last_loss: torch.Tensor | None = None

    def current(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def cached(self) -> torch.Tensor | None:
        if self.last_x is not None and torch.equal(self.last_x, self.current()):
            return self.last_loss
        return None

    def closure(self) -> torch.Tensor:
        hit = self.cached()
        if hit is not None:
            return hit
        model = self.model
        self.opt.zero_grad(set_to_none=False)
        self.evals += 1
        self.last_x = None
        try:
            loss = -model.log_joint() / self.N
        except NotPositiveDefiniteError:
            self.failed = True
            loss = None
        if loss is None or not torch.isfinite(loss):
            self.failed = True
            # an infinite loss makes the line search back off; the gradient is left at zero
            return torch.tensor(math.inf, dtype=model.dtype, device=model.device)
        loss.backward()
        self.last_x, self.last_loss = self.current(), loss.detach()
        return loss.detach()

    def step(self) -> float:
        """One optimiser step; the objective where it ends (NaN where the kernel matrix fails)."""
        self.failed = False
        self.opt.step(self.closure)  # type: ignore[arg-type]  # torch's stub types the closure's loss as float; LBFGS takes a tensor
        hit = self.cached()
        if hit is not None:
            return float(hit)
        with torch.no_grad():
            try:
                return float(-self.model.log_joint() / self.N)
            except NotPositiveDefiniteError:
                return math.nan


def fit(model: HGPLVM, **kwargs) -> list[FitState]:
    """Drain :func:`iter_fit`; returns every state (the last one says why training stopped).

    A ``KeyboardInterrupt`` restores the best parameters seen, warns, and returns the states so far.
    """
    states: list[FitState] = []
    try:
        for s in iter_fit(model, **kwargs):
            states.append(s)
    except KeyboardInterrupt:
        warnings.warn("training interrupted; the best state seen was kept", TrainingWarning, stacklevel=2)
    return states
