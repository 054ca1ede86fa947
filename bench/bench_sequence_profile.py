"""Profile of the whole-clip fit (``estimators.sequence``) on windows of TRAINING clips, one thread: the
time per frame of its two stages (the per-frame start: the multi-start or the dog encoder; the joint
L-BFGS of the windows) and a cProfile of the window stage.

    M=runs/dog_enc.safetensors   # a model with a dog encoder (hgplvm train --encoder), or any H-GPLVM
    python bench/bench_sequence_profile.py --model $M --windows 2 --iters 100

Windows: as ``bench/bench_sequence_variants.py`` (4 training clips evenly spaced, 2 windows of 4 s at 30 fps
each, seed 100), the first ``--windows``. State the load (``uptime``) with the figures.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sequence_variants import training_windows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--clips", default="../shared/data/mann-dog/train")
    p.add_argument("--windows", type=int, default=2)
    p.add_argument("--seq", default="{}", help="SequenceOptions fields as JSON (dynamics_weight 0 unless given)")
    p.add_argument("--top", type=int, default=25, help="rows of the profile (by own time)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from estimators.dog import DogModel, bvh_files, read_motions
    from estimators.dog_encoder import dog_encoder
    from estimators.fit_options import FitOptions
    from estimators.fitting import fit_to_joints
    from estimators.sequence import fit_sequence

    model = DogModel.load(args.model)
    files = sorted(bvh_files(args.clips))
    val_files = [files[round(i * (len(files) - 1) / 3)] for i in range(4)]
    wins, truths, sims = training_windows(model, read_motions(val_files), args.windows, 100)
    n = sum(len(s.joints) for s in sims)
    opt = FitOptions(sequence=True, sequence_options={"dynamics_weight": 0.0, **json.loads(args.seq)})
    fit_sequence(model, truths[0][:12], options=opt)  # warm-up (imports, caches)
    print(f"load average {os.getloadavg()}")
    t0 = time.perf_counter()
    starts = [fit_to_joints(model, s.joints, s.confidence, sequence=True, dynamics=False) for s in sims]
    print(f"per-frame multi-start: {1000 * (time.perf_counter() - t0) / n:.2f} ms/frame")
    if dog_encoder(model) is not None:
        t0 = time.perf_counter()
        for s in sims:
            fit_to_joints(model, s.joints, s.confidence, init="encoder", refine=0)
        print(f"dog encoder alone: {1000 * (time.perf_counter() - t0) / n:.2f} ms/frame")
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for s, st in zip(sims, starts, strict=True):
        fit_sequence(model, s.joints, s.confidence, options=opt, start=st)
    prof.disable()
    print(f"window stage: {1000 * (time.perf_counter() - t0) / n:.2f} ms/frame ({n} frames)")
    pstats.Stats(prof).sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
