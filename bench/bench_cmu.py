"""Reconstruction of held-out CMU 35 frames (cmu35WalkJog.mat ``Ytest``) by projection.

Trains the body-part tree (bench/cmu.py: 6 leaves, legs/arms/upper-body/root, q = 2 everywhere) and a flat
GPLVM with the root's latent dimension (q = 2) on every ``--step``-th training frame, then projects the
169 test frames with all columns observed and with each body part's columns masked, and reports the RMS
error in degrees (masked case: over the masked columns only) beside PCA with q = 2 (least squares on the
observed columns).

Run: python bench/bench_cmu.py [--step 4] [--iters 200]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.cmu import LEAF_ORDER, cmu_tree_spec, load_cmu35, pca_reconstruct, rms
from hgplvm import HGPLVM, TreeSpec


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--step", type=int, default=4)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--marginal", action="store_true",
                    help="also the tree projected with missing='marginal' (project's default before issue #18)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    Y, Yt, _, parts = load_cmu35()
    Ytr = Y[:: args.step]
    D = Y.shape[1]
    print(f"train {Ytr.shape} (every {args.step}th frame), test {Yt.shape}; RMS in degrees")
    models = {}
    for name, spec in [("H-GPLVM tree", cmu_tree_spec(parts)), ("flat GPLVM q=2", TreeSpec.flat(D, 2))]:
        m = HGPLVM(spec, Ytr)
        f0 = float(m.log_joint().detach())
        t = time.perf_counter()
        st = m.fit(max_iter=args.iters)
        print(f"{name}: log joint {f0:.1f} -> {st[-1].objective:.1f} in {len(st)} steps, "
              f"{time.perf_counter() - t:.0f} s ({st[-1].status})", flush=True)
        models[name] = m
    cases = [("full", None)] + [(f"{p} masked", p) for p in LEAF_ORDER]
    extra = ["tree, marginal"] if args.marginal else []
    print(f"{'case':<20}" + "".join(f"{n:>18}" for n in [*models, *extra, "PCA q=2"]))
    for case, part in cases:
        mask = np.ones(D, bool)
        if part:
            mask[parts[part]] = False
        cols = None if part is None else ~mask
        row = []
        for m in models.values():
            p = m.project(Yt, None if part is None else mask)
            row.append(rms(p.mean.numpy(), Yt, cols))
        if args.marginal:
            p = models["H-GPLVM tree"].project(Yt, None if part is None else mask, missing="marginal")
            row.append(rms(p.mean.numpy(), Yt, cols))
        row.append(rms(pca_reconstruct(Ytr, Yt, 2, None if part is None else mask), Yt, cols))
        print(f"{case:<20}" + "".join(f"{v:>18.2f}" for v in row), flush=True)


if __name__ == "__main__":
    main()
