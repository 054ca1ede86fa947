"""The fixed cost of one ``fit_to_joints`` call: the encoder's fit timed on the first T frames of a simulated
sequence-protocol window of the clips (T = 12, 120, 1200: the per-call cost against the per-frame one), best of
``--repeats`` x 30 calls, one torch thread::

    python bench/bench_call_cost.py --model M --clips ../shared/data/mann-dog/test [--options '{"encoder_members": 1}']

``--windows T``: instead, the first 1200 frames as consecutive calls of T frames (the sequence protocol's
windows at T = 120), the best of ``--repeats`` passes in CPU time (one line; for A/B runs of two checkouts
alternated by ``PYTHONPATH``, as in bench/RESULTS.md "Session 13" of the dog encoder).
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

from estimators.dog import DogModel, read_motions
from estimators.evaluate_sequence import SequenceProtocol, sequence_windows, simulate_sequence
from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--clips", required=True)
    p.add_argument("--options", default="{}", help="fit options (JSON) beside init='encoder', refine=0")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--windows", type=int, default=0, help="frames per call over the first 1200 frames (0: off)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    model = DogModel.load(a.model)
    opts = json.loads(a.options)
    wins = sequence_windows(read_motions(a.clips), SequenceProtocol())
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    truth = np.concatenate([w.positions(include_end_sites=True) for w in wins])[:1200]
    x = simulate_sequence(truth, pp, SequenceProtocol(), seed=np.random.default_rng(0))
    if a.windows > 0:
        calls = [(x.joints[i:i + a.windows], x.confidence[i:i + a.windows]) for i in range(0, 1200, a.windows)]
        fit_to_joints(model, *calls[0], init="encoder", refine=0, **opts)  # warm-up
        best = float("inf")
        for _ in range(a.repeats):
            t0 = time.process_time()
            for J, C in calls:
                fit_to_joints(model, J, C, init="encoder", refine=0, **opts)
            best = min(best, (time.process_time() - t0) / len(calls))
        print(f"{a.windows:5d} frames a call, {len(calls)} calls: {1e3 * best:7.1f} ms/call (CPU), "
              f"{a.windows / best:7.0f} frames/s")
        return 0
    for T in (12, 120, 1200):
        J, C = x.joints[:T], x.confidence[:T]
        fit_to_joints(model, J, C, init="encoder", refine=0, **opts)  # warm-up
        n = max(3, 3600 // T)
        best = float("inf")
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            for _ in range(n):
                fit_to_joints(model, J, C, init="encoder", refine=0, **opts)
            best = min(best, (time.perf_counter() - t0) / n)
        print(f"{T:5d} frames a call: {1e3 * best:7.1f} ms/call, {T / best:7.0f} frames/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
