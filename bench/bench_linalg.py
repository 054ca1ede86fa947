"""The dense pieces of one exact node's objective + gradient, scipy's LAPACK against torch's, at one size.

Prints, for an SPD matrix of size ``--n`` (float64): Cholesky (torch ``cholesky_ex`` vs scipy ``potrf`` as
:mod:`hgplvm.linalg` calls it), the inverse for the gradient (torch ``cholesky_inverse`` vs scipy ``potri``
in place), the solve for ``d`` columns, and the fused density's forward + backward on either set of routines;
then
scipy's ``potrf`` at n = 300 with and without the thread limit (the reason for threadpoolctl: on a busy
machine an unlimited OpenBLAS can be hundreds of times slower; on a quiet one the two are close).

Run: ``python bench/bench_linalg.py [--n 2000] [--d 56] [--reps 5]`` (one torch thread).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import hgplvm.linalg as hl
from bench._timing import median_seconds


def spd(n: int, rng: np.random.Generator) -> torch.Tensor:
    A = torch.tensor(rng.standard_normal((n, n)))
    return A @ A.T / n + torch.eye(n, dtype=torch.float64)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--d", type=int, default=56)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    K = spd(args.n, rng)
    L = torch.linalg.cholesky(K)
    copies = iter([L.clone() for _ in range(args.reps + 1)])  # potri overwrites its factor: one copy per run
    T = torch.tensor(rng.standard_normal((args.n, args.d)))
    print(f"n = {args.n}, d = {args.d}, float64, torch threads 1 (scipy BLAS held to it); load {os.getloadavg()[0]:.2f}")
    rows = [
        ("Cholesky  torch cholesky_ex", lambda: torch.linalg.cholesky_ex(K)),
        ("Cholesky  scipy potrf", lambda: hl._lapack_cholesky(K)),
        ("inverse   torch cholesky_inverse", lambda: torch.cholesky_inverse(L)),
        ("inverse   scipy potri in place", lambda: hl._inverse_in_place(next(copies))),
        ("solve     torch cholesky_solve", lambda: torch.cholesky_solve(T, L)),
        ("solve     scipy potrs", lambda: hl._cholesky_solve(T, L)),
    ]
    X = torch.tensor(rng.standard_normal((args.n, 2)), requires_grad=True)
    ls, s, nz = (torch.tensor(v, dtype=torch.float64) for v in ([0.7, 1.1], 1.3, 0.05))

    def fused():
        X.grad = None
        hl.rbf_gaussian_log_density(X, ls, s, nz, T).backward()

    def fused_torch():
        saved = hl.LAPACK_MIN_SIZE
        hl.LAPACK_MIN_SIZE = 10**9  # torch's routines throughout (the path of other devices)
        try:
            fused()
        finally:
            hl.LAPACK_MIN_SIZE = saved

    rows.append(("fused density fwd+bwd, scipy LAPACK", fused))
    rows.append(("fused density fwd+bwd, torch routines", fused_torch))
    for name, fn in rows:
        print(f"  {name:<40} {median_seconds(fn, args.reps):8.4f} s")
    from scipy.linalg import lapack
    from threadpoolctl import threadpool_limits

    K3 = spd(300, rng).numpy()
    free = median_seconds(lambda: lapack.dpotrf(K3.T, lower=0), 20)
    with threadpool_limits(1):
        one = median_seconds(lambda: lapack.dpotrf(K3.T, lower=0), 20)
    print(f"  potrf n = 300: scipy BLAS unlimited {free * 1e3:.2f} ms, one thread {one * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
