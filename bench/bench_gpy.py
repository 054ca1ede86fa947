"""hgplvm vs GPy's GPLVM on CMU subject 35 walk/jog: objective+gradient time and fixed-iteration training.

Same data (cmu35WalkJog.mat Y, the 56 non-constant channels, centred, first N frames of an even
subsampling), same model (one node, q = 2, ARD RBF + Gaussian noise, no prior on X: GPy's GPLVM objective),
same PCA initialisation, same thread count for both (torch and numpy/BLAS limited to --threads).

Run: python bench/bench_gpy.py [--sizes 500,1000,2000] [--iters 50] [--threads 1]
Prints per-size rows and the ratios GPy / hgplvm (> 1 means hgplvm is faster).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._timing import median_seconds
from bench.cmu import shared_data_dir
from hgplvm import HGPLVM, TreeSpec


def load(n: int) -> np.ndarray:
    import scipy.io

    Y = scipy.io.loadmat(shared_data_dir() / "cmu" / "cmu35WalkJog.mat")["Y"].astype(np.float64)
    Y = Y[:, Y.std(0) > 1e-9]
    idx = np.linspace(0, Y.shape[0] - 1, n).round().astype(int) if n <= Y.shape[0] else np.arange(n) % Y.shape[0]
    Y = Y[idx]
    return Y - Y.mean(0)


def ours(Y: np.ndarray, X0: np.ndarray) -> HGPLVM:
    m = HGPLVM(TreeSpec.flat(Y.shape[1], 2, root_prior="none"), Y, scaling="none", lengthscale_prior=None)
    m.nodes["root"].set_latents(torch.tensor(X0))
    return m


def pca_start(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The data ``Y`` of size ``n`` and its PCA start ``X0`` (unit variance per dimension)."""
    Y = load(n)
    U, S, _ = np.linalg.svd(Y, full_matrices=False)
    X0 = U[:, :2] * S[:2]
    return Y, X0 / X0.std(0)


def matched(Y: np.ndarray, X0: np.ndarray, b) -> HGPLVM:
    """:func:`ours` started from the GPy model ``b``'s hyperparameters."""
    a = ours(Y, X0)
    a.nodes["root"].kernel.outputscale = float(b.kern.variance.values[0])
    a.nodes["root"].kernel.base_kernel.lengthscale = torch.tensor(np.array(b.kern.lengthscale))
    a.nodes["root"].noise = float(b.likelihood.variance.values[0])
    return a


def theirs(Y: np.ndarray, X0: np.ndarray):
    import GPy

    m = GPy.models.GPLVM(Y, 2, X=X0.copy(), kernel=GPy.kern.RBF(2, ARD=True))
    return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="500,1000,2000")
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import GPy  # noqa: F401  (load GPy's and scipy's BLAS before limiting threads, so the limit reaches them)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    # the first torch optimiser of a process imports torch._dynamo (seconds); keep it out of the timings
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
    print(f"threads {args.threads}; {args.iters} L-BFGS iterations; times are medians of {args.reps}")
    print(f"{'N':>6} {'eval ours':>10} {'eval GPy':>10} {'ratio':>6} | {'train ours':>10} {'train GPy':>10} "
          f"{'ratio':>6} | {'final ours':>12} {'final GPy':>12}")
    with threadpool_limits(args.threads):
        for n in (int(s) for s in args.sizes.split(",")):
            Y, X0 = pca_start(n)
            b = theirs(Y, X0)
            a = matched(Y, X0, b)  # start both from the same hyperparameters
            assert abs(float(a.log_joint().detach()) - float(b.log_likelihood())) < 1e-5 * abs(float(b.log_likelihood()))

            def ev_a(a=a):
                a.zero_grad()
                a.log_joint().backward()

            x = b.optimizer_array.copy()

            def ev_b(b=b, x=x):
                b._objective_grads(x)

            ta = median_seconds(ev_a, args.reps)
            tb = median_seconds(ev_b, args.reps)
            t = time.perf_counter()
            a.fit(max_iter=args.iters, tol=0.0)
            tra = time.perf_counter() - t
            t = time.perf_counter()
            b.optimize("lbfgsb", max_iters=args.iters)
            trb = time.perf_counter() - t
            fa, fb = float(a.log_joint().detach()), float(b.log_likelihood())
            print(f"{n:>6} {ta:>10.4f} {tb:>10.4f} {tb / ta:>6.2f} | {tra:>10.2f} {trb:>10.2f} {trb / tra:>6.2f} | "
                  f"{fa:>12.2f} {fb:>12.2f}", flush=True)


if __name__ == "__main__":
    main()
