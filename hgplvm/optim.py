"""A per-row L-BFGS for many independent small problems at once (projection, fitting, sampling modes).

``B`` independent objectives of ``n`` parameters each are minimised together: one batched evaluation per
line-search trial, but every row keeps its own memory, direction and step, so a hard row neither holds back nor
disturbs the easy ones. One torch L-BFGS over the sum of the rows' objectives shares its line search and
curvature pairs across rows: projecting the 169 held-out CMU frames with it reached a mean objective of 8.2
per frame after 100 iterations (4 starts), this reaches 14.3 from one start in the same iterations.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable

import torch
from tqdm.auto import tqdm

__all__ = ["batched_lbfgs"]


def batched_lbfgs(
    fun: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    *,
    max_iter: int = 50,
    history: int = 8,
    tol: float = 1e-6,
    max_ls: int = 12,
    c1: float = 1e-4,
    progress: bool = False,
    desc: str = "fit",
) -> tuple[torch.Tensor, torch.Tensor, dict[str, int]]:
    """Minimise ``B`` independent problems at once with a per-row L-BFGS.

    Parameters
    ----------
    fun
        ``fun(x (b, n), rows (b,) int64) -> f (b,)``: the objectives of rows ``rows`` at ``x``;
        differentiable in ``x``. Rows are independent (the gradient of ``f.sum()`` is per row).
    x0
        ``(B, n)`` starting points.
    max_iter, history
        Iterations and L-BFGS memory.
    tol
        A row stops when its objective changes by less than ``tol * (1 + |f|)`` in an iteration or its
        gradient's max-norm falls below ``tol``.
    max_ls
        Backtracking halvings of the Armijo line search (a row whose search fails stops).

    Returns
    -------
    x : (B, n), f : (B,), stats : {"iterations", "evaluations" (rows evaluated, summed)}
    """
    _check_arguments(x0, max_iter, history, tol, max_ls, c1)
    B, n = x0.shape
    evaluate = _Objective(fun)
    x = x0.detach().clone()
    all_rows = torch.arange(B, device=x0.device)
    if n == 0 or max_iter <= 0:
        f, _ = evaluate(x, all_rows) if n else (fun(x, all_rows).detach(), None)
        return x, f, {"iterations": 0, "evaluations": evaluate.evals}
    f, g = evaluate(x, all_rows)
    memory = _Memory(history, B, n, x0.dtype, x0.device)
    active = torch.isfinite(f)
    it = 0
    bar = tqdm(total=max_iter, desc=desc, disable=not progress, leave=False)
    for it in range(1, max_iter + 1):  # noqa: B007
        rows = active.nonzero().squeeze(1)
        if rows.numel() == 0:
            break
        gr = g[rows]
        d, gd, step = memory.direction(rows, gr)
        x_r, f_r = x[rows], f[rows]
        new_x, new_f, new_g, ok = _line_search(evaluate, rows, x_r, f_r, gr, d, gd, step, max_ls, c1)
        memory.update(rows, new_x - x_r, new_g - gr, ok)
        change = (f_r - new_f).abs()
        x[rows], f[rows], g[rows] = new_x, new_f, new_g
        done = ~ok | (change < tol * (1 + new_f.abs())) | (new_g.abs().amax(-1) < tol)
        active[rows[done]] = False
        bar.update(1)
    bar.close()
    return x, f, {"iterations": it, "evaluations": evaluate.evals}


def _check_arguments(x0: torch.Tensor, max_iter: int, history: int, tol: float, max_ls: int, c1: float) -> None:
    if not isinstance(x0, torch.Tensor) or x0.ndim != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a (B, n) floating tensor, got {getattr(x0, 'shape', type(x0).__name__)}")
    for name, v, low in (("max_iter", max_iter, 0), ("history", history, 1), ("max_ls", max_ls, 1)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
    if not (math.isfinite(tol) and tol >= 0) or not (math.isfinite(c1) and 0 < c1 < 1):
        raise ValueError(f"need a finite tol >= 0 and 0 < c1 < 1, got tol={tol!r}, c1={c1!r}")
    if not torch.isfinite(x0).all():
        raise ValueError("x0 contains NaN or inf")


class _Objective:
    """``fun`` with its gradient: a non-finite row reads (inf, 0); ``evals`` counts the rows evaluated."""

    def __init__(self, fun: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> None:
        self.fun = fun
        self.evals = 0

    def __call__(self, x: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.evals += int(rows.shape[0])
        with torch.enable_grad():
            xv = x.detach().requires_grad_(True)
            f = self.fun(xv, rows)
            if f.shape != rows.shape:
                raise ValueError(f"batched_lbfgs: the objective must return one value per row, shape "
                                 f"{tuple(rows.shape)}, got {tuple(f.shape)}")
            (g,) = torch.autograd.grad(f.sum(), xv)
        f = f.detach().to(x.dtype)  # an objective in another dtype than x0 (e.g. float64 of float32 latents)
        bad = ~torch.isfinite(f) | ~torch.isfinite(g).all(-1)
        if bad.any():
            f = torch.where(bad, torch.full_like(f, math.inf), f)
            g = torch.where(bad[:, None], torch.zeros_like(g), g)
        return f, g


class _Memory:
    """Every row's L-BFGS memory: ``history`` curvature pairs in a ring (newest before ``head``), the
    pairs' ``1 / s.y``, which of them are set, and the initial inverse-Hessian scale ``gamma``."""

    def __init__(self, history: int, B: int, n: int, dt: torch.dtype, dev: torch.device) -> None:
        self.history = history
        self.S = torch.zeros(history, B, n, dtype=dt, device=dev)
        self.Y = torch.zeros(history, B, n, dtype=dt, device=dev)
        self.rho = torch.zeros(history, B, dtype=dt, device=dev)
        self.valid = torch.zeros(history, B, dtype=torch.bool, device=dev)
        self.gamma = torch.ones(B, dtype=dt, device=dev)
        self.head = 0

    def direction(self, rows: torch.Tensor, gr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The search direction of rows ``rows`` (gradients ``gr``), its slope and the first trial step.

        A row whose direction does not descend takes steepest descent and has its memory cleared."""
        S, Y, rho, valid, history, head = self.S, self.Y, self.rho, self.valid, self.history, self.head
        # the active rows' memory, gathered once (all rows active: the memory itself)
        if rows.numel() == S.shape[1]:
            Sr, Yr, rhor, vr = S, Y, rho, valid
        else:
            Sr, Yr, rhor, vr = S[:, rows], Y[:, rows], rho[:, rows], valid[:, rows]
        vm = vr.to(S.dtype)
        # two-loop recursion, newest pair first
        q = gr.clone()
        alphas = []
        order = [(head - 1 - k) % history for k in range(history)]
        for h in order:
            a = rhor[h] * (Sr[h] * q).sum(-1) * vm[h]
            q = q - a[:, None] * Yr[h]
            alphas.append(a)
        r = q * self.gamma[rows, None]
        for h, a in zip(reversed(order), reversed(alphas), strict=True):
            b = rhor[h] * (Yr[h] * r).sum(-1) * vm[h]
            r = r + (a - b)[:, None] * Sr[h]
        d = -r
        gd = (gr * d).sum(-1)
        reset = ~(gd < 0)
        if reset.any():  # not a descent direction: steepest descent, memory cleared
            d = torch.where(reset[:, None], -gr, d)
            gd = torch.where(reset, -(gr * gr).sum(-1), gd)
            valid[:, rows[reset]] = False
            vr = valid[:, rows]
        fresh = ~vr.any(0)
        step = torch.where(fresh, 1.0 / gr.abs().sum(-1).clamp_min(1.0), torch.ones_like(gd))
        return d, gd, step

    def update(self, rows: torch.Tensor, s: torch.Tensor, yv: torch.Tensor, ok: torch.Tensor) -> None:
        """Store the step ``s`` and gradient change ``yv`` of rows ``rows`` where the line search succeeded
        (``ok``) with positive curvature; a row whose search failed forgets its pair at ``head``."""
        head = self.head
        sy = (s * yv).sum(-1)
        good = ok & (sy > 1e-12 * (s * s).sum(-1).sqrt() * (yv * yv).sum(-1).sqrt())
        self.S[head, rows] = torch.where(good[:, None], s, self.S[head, rows])
        self.Y[head, rows] = torch.where(good[:, None], yv, self.Y[head, rows])
        self.rho[head, rows] = torch.where(good, 1.0 / sy.clamp_min(1e-300), self.rho[head, rows])
        self.valid[head, rows] = good | (self.valid[head, rows] & ~ok)
        self.gamma[rows] = torch.where(good, sy / (yv * yv).sum(-1).clamp_min(1e-300), self.gamma[rows])
        self.head = (head + 1) % self.history


def _line_search(
    evaluate: _Objective,
    rows: torch.Tensor,
    x_r: torch.Tensor,
    f_r: torch.Tensor,
    gr: torch.Tensor,
    d: torch.Tensor,
    gd: torch.Tensor,
    step: torch.Tensor,
    max_ls: int,
    c1: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Armijo backtracking of rows ``rows`` from ``x_r`` (objective ``f_r``, gradient ``gr``) along ``d``
    (slope ``gd``) from the trial ``step`` (updated in place); only the rows still searching are evaluated.

    Returns the new points, objectives and gradients (the old ones where the search failed) and ``ok``."""
    new_x, new_f, new_g = x_r.clone(), f_r.clone(), gr.clone()
    ok = torch.zeros(rows.shape[0], dtype=torch.bool, device=x_r.device)
    todo = torch.arange(rows.shape[0], device=x_r.device)
    for _ in range(max_ls):
        xt = x_r[todo] + step[todo, None] * d[todo]
        ft, gt = evaluate(xt, rows[todo])
        acc = ft <= f_r[todo] + c1 * step[todo] * gd[todo]
        if acc.any():
            sel = todo[acc]
            new_x[sel], new_f[sel], new_g[sel] = xt[acc], ft[acc], gt[acc]
            ok[sel] = True
        todo = todo[~acc]
        if todo.numel() == 0:
            break
        # quadratic interpolation of the step, kept within [0.1, 0.5] of the last one
        st = step[todo]
        denom = 2 * (ft[~acc] - f_r[todo] - st * gd[todo])
        quad = torch.where(torch.isfinite(denom) & (denom > 0), -gd[todo] * st * st / denom, 0.5 * st)
        step[todo] = torch.clamp(quad, 0.1 * st, 0.5 * st)
    return new_x, new_f, new_g, ok
