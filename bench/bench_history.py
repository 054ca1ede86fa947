"""L-BFGS memory (``history_size``) of :func:`hgplvm.fit`: final objective after a fixed number of iterations.

The choice of the default (20) was made from this run: CMU 35 walk/jog one-node GPLVM (the data and start of
``bench/bench_gpy.py``, GPy's objective printed beside) and the 9-node dog tree on MANN training frames.

Run: ``python bench/bench_history.py [--sizes 500,1000,2000] [--iters 50] [--histories 10,20,50]
[--dog-frames 600] [--dog-iters 100]`` (one thread for torch and BLAS).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_gpy import matched, pca_start, theirs
from bench.cmu import shared_data_dir


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="500,1000,2000")
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--histories", default="10,20,50")
    ap.add_argument("--dog-frames", type=int, default=600)
    ap.add_argument("--dog-iters", type=int, default=100)
    args = ap.parse_args()
    import GPy  # noqa: F401  (load its BLAS before the thread limit)
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    hs = [int(h) for h in args.histories.split(",")]
    with threadpool_limits(1):
        print(f"CMU 35 one node, {args.iters} L-BFGS iterations: final log likelihood (higher is better)")
        print(f"{'N':>6} " + " ".join(f"{'h=' + str(h):>14}" for h in hs) + f" {'GPy':>14}")
        for n in (int(s) for s in args.sizes.split(",")):
            Y, X0 = pca_start(n)
            b = theirs(Y, X0)
            row = []
            for h in hs:
                a = matched(Y, X0, b)
                a.fit(max_iter=args.iters, tol=0.0, history_size=h)
                row.append(float(a.log_joint().detach()))
            b.optimize("lbfgsb", max_iters=args.iters)
            print(f"{n:>6} " + " ".join(f"{v:>14.2f}" for v in row) + f" {float(b.log_likelihood()):>14.2f}",
                  flush=True)
        if args.dog_frames > 0:
            from estimators.dog import read_motions, train_dog_model

            ms = read_motions(shared_data_dir() / "mann-dog" / "train")
            m = train_dog_model(ms, num_frames=args.dog_frames, max_iter=0, model_options={"lengthscale_floor": 0.3})
            sd = copy.deepcopy(m.prior.state_dict())
            print(f"dog tree, {args.dog_frames} MANN training frames, {args.dog_iters} iterations: final log joint")
            for h in hs:
                m.prior.load_state_dict(sd)
                t = time.perf_counter()
                st = m.prior.fit(max_iter=args.dog_iters, tol=0.0, history_size=h)
                print(f"  h={h:<3} {st[-1].objective:>12.2f}  ({st[-1].evaluations} evaluations, "
                      f"{time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
