"""Whole-clip fitting settings on windows of TRAINING clips (model selection for ``estimators.sequence``):
the per-frame fit (its 4-hypothesis combination and its best hypothesis), per-frame + smoothing
(``--smoothing``, default 1) and whole-clip variants, every variant starting from the same per-frame fits.

    D=runs/dog_dyn.safetensors   # docs/sequence_protocol.md
    python bench/bench_sequence_variants.py --model $D --variants '{"w0": {"fit": {"smoothness": 1.0},
        "seq": {"dynamics_weight": 0}}, "w1": {"fit": {"smoothness": 1.0}, "seq": {"dynamics_weight": 1}}}'

Windows: ``--clips`` training clips, 4 evenly spaced over the sorted list, 2 windows of 4 s at 30 fps each
(the sequence protocol's, docs/sequence_protocol.md), seed 100; the first ``--windows`` of them. A variant:
``{"fit": FitOptions fields, "seq": SequenceOptions fields}``. Prints MPJPE all / visible / occluded (mm),
the acceleration error (mm/frame^2) and frames/s (the variant's window stage plus the per-frame start).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from _record import portable


def training_windows(model, motions, windows: int, seed: int):
    """The 4 s windows (2 per clip) of ``motions`` and the sequence protocol's simulated input of each:
    (windows, truths (T, P, 3) each, simulations). The seeds: ``[seed, window, 7]``."""
    from estimators.evaluate_sequence import SequenceProtocol, sequence_windows, simulate_sequence
    from estimators.simulate import point_parts

    proto = SequenceProtocol(window_seconds=4.0, windows_per_clip=2)
    wins = sequence_windows(list(motions), proto)[:windows]
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    truths = [w.positions(include_end_sites=True) for w in wins]
    sims = [simulate_sequence(t, pp, proto, seed=np.random.default_rng(np.random.SeedSequence([seed, i, 7])))
            for i, t in enumerate(truths)]
    return wins, truths, sims


def window_scores(sims, preds: list, secs: float) -> dict:
    """MPJPE all / visible / occluded (mm), acceleration error (mm/frame^2) and frames/s of ``preds`` (one
    (T, P, 3) array per simulation of ``sims``) fitted in ``secs``."""
    from estimators.evaluate_sequence import acceleration_error

    occ = np.concatenate([s.occluded for s in sims])
    e = 1000 * np.linalg.norm(np.concatenate(preds) - np.concatenate([s.truth for s in sims]), axis=-1)
    acc = float(np.mean([acceleration_error(q, s.truth) for q, s in zip(preds, sims, strict=True)]))
    return {"all": float(e.mean()), "visible": float(e[~occ].mean()), "occluded": float(e[occ].mean()),
            "accel": acc, "fps": sum(len(q) for q in preds) / secs}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="H-GPLVM trained with --dynamics")
    p.add_argument("--variants", default="{}", help="JSON: name -> {fit: {...}, seq: {...}}")
    p.add_argument("--clips", default="../shared/data/mann-dog/train")
    p.add_argument("--windows", type=int, default=8)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--smoothing", default="1", help="smoothness values of the per-frame + smoothing baselines "
                   "(comma-separated; empty: none)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from estimators.dog import DogModel, bvh_files, read_motions
    from estimators.evaluate import write_json
    from estimators.fit_options import FitOptions
    from estimators.fitting import fit_to_joints
    from estimators.sequence import SequenceOptions, fit_sequence, sequence_start

    variants = json.loads(args.variants)
    model = DogModel.load(args.model)
    files = sorted(bvh_files(args.clips))
    val_files = [files[round(i * (len(files) - 1) / 3)] for i in range(4)]
    wins, truths, sims = training_windows(model, read_motions(val_files), args.windows, args.seed)
    fit_to_joints(model, truths[0][:8])  # warm-up
    out: dict = {"windows": [w.name for w in wins], "model": portable(args.model), "results": {}}

    def score(name: str, preds: list, secs: float) -> None:
        r = out["results"][name] = window_scores(sims, preds, secs)
        print(f"{name:<32} all {r['all']:6.1f} visible {r['visible']:6.1f} occluded {r['occluded']:6.1f} "
              f"accel {r['accel']:6.1f} fps {r['fps']:6.1f}", flush=True)

    t0 = time.perf_counter()
    starts = [fit_to_joints(model, s.joints, s.confidence, sequence=True, dynamics=False) for s in sims]
    pf = time.perf_counter() - t0
    score("per frame (combination)", [r.joints for r in starts], pf)
    score("per frame (best hypothesis)", [r.map_joints for r in starts], pf)
    for lam in [float(x) for x in args.smoothing.split(",") if x.strip()]:
        t0 = time.perf_counter()
        sm = [fit_to_joints(model, s.joints, s.confidence, sequence=True, dynamics=False, smoothness=lam)
              for s in sims]
        score(f"per frame + smoothing {lam:g}", [r.joints for r in sm], time.perf_counter() - t0)
    # per-frame starts by (start, start_refine, init) of the variants' SequenceOptions (stage 1 of the fit)
    cache: dict = {(SequenceOptions().start, SequenceOptions().start_refine, ()): (starts, pf)}
    for name, v in variants.items():
        opt = FitOptions(sequence=True, sequence_options=v.get("seq", {}), **v.get("fit", {}))
        so = SequenceOptions.from_mapping(opt.sequence_options)
        key = (so.start, so.start_refine, so.init)
        if key not in cache:
            t0 = time.perf_counter()
            st = [sequence_start(model, s.joints, s.confidence, options=opt) for s in sims]
            cache[key] = (st, time.perf_counter() - t0)
            score(f"{name}: its start", [r.joints for r in st], cache[key][1])
        vst, vpf = cache[key]
        t0 = time.perf_counter()
        res = [fit_sequence(model, s.joints, s.confidence, options=opt, start=st) for s, st in zip(sims, vst,
                                                                                                    strict=True)]
        score(name, [r.joints for r in res], time.perf_counter() - t0 + vpf)
    out["load_average"] = list(__import__("os").getloadavg())
    if args.json:
        write_json(out, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
