"""Measure the two degeneracies of joint MAP H-GPLVM training and the remedies, on training data only.

CMU subject 35 walk/jog training trials (cmu35WalkJog.mat ``Y``); three training trials are held out as a
validation set (the file's ``Ytest`` is not touched). For each setting we train the body-part tree
(bench/cmu.py) and report: the final objective, the smallest lengthscale of any node, the scale of the
non-root latents, and the validation RMS (degrees) of projecting held-out frames with all columns observed
and with each body part masked in turn (the masked part's columns; ``--parts all``, the default, or one part).

Settings:
  raw          no remedy (non-root latents free, no lengthscale prior)
  std          non-root latents standardised inside the objective (pitfall 3 remedy), no lengthscale prior
  std+floor    std + lengthscale floor 0.25 (the reference's fix)
  std+gamma    std + Gamma(2, 2) lengthscale prior (mode 0.5, mean 1)
  std+gamma4   std + Gamma(4, 4) lengthscale prior (mode 0.75, mean 1: tighter)
  gamma+floor  std + Gamma(2, 2) prior + floor 0.25

Run: python bench/bench_degeneracies.py [--step 8] [--iters 150]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.cmu import LEAF_ORDER, cmu_tree_spec, load_cmu35
from hgplvm import HGPLVM

NOISE_PRESETS = {
    "raw": {"standardise_latents": False, "lengthscale_prior": None},
    "std": {"lengthscale_prior": None},
    "std+floor": {"lengthscale_prior": None, "lengthscale_floor": 0.25},
    "std+gamma": {"lengthscale_prior": {"type": "gamma", "concentration": 2.0, "rate": 2.0}},
    "std+gamma4": {"lengthscale_prior": {"type": "gamma", "concentration": 4.0, "rate": 4.0}},
    "gamma+floor": {"lengthscale_prior": {"type": "gamma", "concentration": 2.0, "rate": 2.0},
                    "lengthscale_floor": 0.25},
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--step", type=int, default=8, help="frame subsampling of the training trials")
    ap.add_argument("--iters", type=int, default=150)
    ap.add_argument("--settings", default=",".join(NOISE_PRESETS))
    ap.add_argument("--json", default=None)
    ap.add_argument("--parts", default="all", help="'all' (each part masked in turn) or one part name")
    args = ap.parse_args()
    torch.set_num_threads(1)
    import scipy.io

    from bench.cmu import shared_data_dir

    lbls = scipy.io.loadmat(shared_data_dir() / "cmu" / "cmu35WalkJog.mat")["lbls"].argmax(1)
    Y, _, _, parts = load_cmu35()
    val_trials = [3, 12, 25]
    is_val = np.isin(lbls, val_trials)
    Ytr, Yval = Y[~is_val][:: args.step], Y[is_val][:: args.step]
    masked = list(LEAF_ORDER) if args.parts == "all" else [args.parts]
    print(f"train {Ytr.shape}, validation {Yval.shape} (trials {val_trials}); {args.iters} L-BFGS iterations")
    print("validation RMS (deg): full, each part masked (its columns), and the mean over the masked parts")
    print(f"{'setting':<12} {'objective':>10} {'min ls':>7} {'full':>6} " + " ".join(f"{p[:9]:>9}" for p in masked)
          + f" {'mean':>6}")
    rows = []
    for name in args.settings.split(","):
        model = HGPLVM(cmu_tree_spec(parts), Ytr, **NOISE_PRESETS[name])
        t0 = time.perf_counter()
        states = model.fit(max_iter=args.iters)
        t = time.perf_counter() - t0
        minls = min(float(n.lengthscale.min()) for n in model.nodes.values())
        scale = min(float(n.X.detach().std()) for k, n in model.nodes.items() if k != "root")
        full = model.project(Yval, None)
        rms_full = float(np.sqrt(((full.mean.numpy() - Yval) ** 2).mean()))
        per_part = {}
        for part_name in masked:
            mask = np.ones(Y.shape[1], bool)
            mask[parts[part_name]] = False
            proj = model.project(Yval, mask)
            per_part[part_name] = float(np.sqrt(((proj.mean.numpy() - Yval)[:, ~mask] ** 2).mean()))
        mean_masked = float(np.mean(list(per_part.values())))
        row = dict(setting=name, objective=states[-1].objective, steps=len(states), seconds=t,
                   min_lengthscale=minls, min_child_latent_std=scale, val_rms_full=rms_full,
                   val_rms_masked=per_part, val_rms_masked_mean=mean_masked)
        rows.append(row)
        print(f"{name:<12} {row['objective']:>10.1f} {minls:7.3f} {rms_full:6.2f} "
              + " ".join(f"{per_part[p]:>9.2f}" for p in masked) + f" {mean_masked:6.2f}  ({t:.0f} s, child std "
              f"{scale:.2e})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
