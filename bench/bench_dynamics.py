"""Cost of the dynamics prior in training: seconds per objective + gradient evaluation of the dog tree on the
same training frames with and without GP dynamics (one thread), and the ratio. An L-BFGS iteration is
about 1.1-1.5 evaluations either way, so the ratio is that of the training time.

    python bench/bench_dynamics.py --data ../shared/data/mann-dog/train --frames 2000 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--every", type=int, default=4)
    p.add_argument("--run", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dynamics", default="root,back_left_leg,front_left_leg,back_right_leg,front_right_leg")
    args = p.parse_args()
    torch.set_num_threads(1)
    import numpy as np

    from estimators.dog import _training_selection, dog_tree_spec, parts_for_skeleton, read_motions
    from hgplvm import HGPLVM
    from skeleton.features import FeatureLayout

    motions = read_motions(args.data)
    sel = _training_selection(motions, args.frames, args.every, args.run)
    sk = motions[0].skeleton
    layout = FeatureLayout.for_skeleton(sk, parts_for_skeleton(sk), ignore_joint_translations=True)
    Y = np.concatenate([layout.to_features(m)[0] for m, _ in sel])
    times = np.concatenate([t for _, t in sel])
    seqs = np.concatenate([np.full(len(t), i) for i, (_, t) in enumerate(sel)])
    spec = dog_tree_spec(layout, 3)
    out = {}
    for name, dyn in (("without", None), ("with", args.dynamics.split(","))):
        m = HGPLVM(spec, Y, times=times, sequences=seqs, lengthscale_floor=0.3, dynamics=dyn)
        secs = []
        for _ in range(args.repeats + 1):
            m.zero_grad()
            t0 = time.perf_counter()
            (-m.log_joint()).backward()
            secs.append(time.perf_counter() - t0)
        out[name] = float(np.median(secs[1:]))  # the first one warms up
        pairs = sum(d.num_pairs for d in m.dynamics.values())
        print(f"{name} dynamics: {out[name]:.2f} s per evaluation (median of {args.repeats}); N = {m.num_frames}, "
              f"dynamics pairs {pairs}", flush=True)
    print(f"ratio with / without: {out['with'] / out['without']:.2f}; load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
