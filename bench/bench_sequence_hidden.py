"""The hidden leg over time (issue #12): the temporal particle conditional (:mod:`hgplvm.temporal`) against
per-frame predictors, in feature space.

``features``: windows of 4 s at 30 fps of the ``--holdout`` TRAINING clips (indices into the sorted list;
they and ``--exclude`` are never particles); in each window each leg in turn is hidden for one segment of
0.3-1.5 s (uniform length, uniform position, seeded), the rest of the pose true in every frame and the leg
itself true outside its segment. The leg's columns at the hidden frames are predicted by

- ``temporal:NAME``: :class:`hgplvm.temporal.TemporalConditional` on the other training clips at 30 fps,
  each named setting of ``--settings`` (JSON: name -> constructor keywords + ``target_weight``);
- ``interp``: the leg's own columns linearly interpolated between the frames before and after the gap;
- ``knn``: per-frame k nearest neighbours (10, weights 1 / distance) of the visible columns on the same
  particle frames (bench/bench_hidden_leg.py's regressor);
- ``leafcond``: the per-frame particle conditional of ``--model`` (``LeafConditional``, the projection's
  DEFAULT_CONDITIONAL, weights from the observed columns), a model trained without the holdout clips.

Error: forward kinematics of the pose with the predicted leg (heading frame), mean distance over the leg's
joints and end sites at the hidden frames (mm), averaged over legs (bench/bench_hidden_leg.py's helpers).

    V=runs/v1000.safetensors   # hgplvm train on the training clips without 4, 13, 22, 31 (bench/RESULTS.md)
    python bench/bench_sequence_hidden.py features --model $V --holdout 4,13,22,31 --exclude 0,11,33

``fit``: the whole-clip fit (``hgplvm_whole``'s settings) with :class:`estimators.temporal_prior.HiddenLeafPrior`
on the windows of bench/bench_sequence_variants.py (2 each of training clips 0, 11, 22, 33, seed 100), every
variant from the same per-frame starts, beside per frame, per frame + smoothing 3 and ``whole`` (no targets);
particles: the training clips not in ``--exclude`` (which must hold the scored clips)::

    python bench/bench_sequence_hidden.py fit --model $M --variants '{"chosen": {}, "replace": {"mode": "replace"}}'

A variant ``{"blend": [name, ...]}`` scores the mean of earlier variants' fitted joints (no new fit).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _record import portable
from bench_hidden_leg import LEGS, Regressors, fk_points, leg_points
from bench_sequence_variants import training_windows, window_scores

from estimators.evaluate import write_json

DEFAULT_SETTINGS = {
    "frame": {"offsets": [0]},
    "w6": {"offsets": [-6, -3, 0, 3, 6]},
    "frame+bridge": {"offsets": [0], "bridge": True},
    "w6+bridge": {"offsets": [-6, -3, 0, 3, 6], "bridge": True},
}


def particle_sequences(layout, motions, step: int) -> list[np.ndarray]:
    """Each clip's feature rows at ``1 / step`` of its frame rate (one sequence per clip)."""
    return [layout.to_features(m.subsample(step))[0] for m in motions]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("features", help="feature-space test on held-out training clips")
    f.add_argument("--model", required=True, help="a model trained without the holdout clips (its layout, leafcond)")
    f.add_argument("--train-clips", default="../shared/data/mann-dog/train")
    f.add_argument("--holdout", default="4,13,22,31", help="scored training clips (indices into the sorted list)")
    f.add_argument("--exclude", default="", help="more training clips kept out of the particle set")
    f.add_argument("--settings", default=None, help="JSON name -> TemporalConditional keywords (+ target_weight, "
                   "bridge: TemporalConditional.predict's)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--fps", type=float, default=30.0)
    f.add_argument("--json", default=None)
    g = sub.add_parser("fit", help="the whole-clip fit with HiddenLeafPrior on windows of training clips")
    g.add_argument("--model", required=True, help="the per-frame model (hgplvm_whole's)")
    g.add_argument("--train-clips", default="../shared/data/mann-dog/train")
    g.add_argument("--exclude", default="0,4,11,13,22,31,33", help="training clips kept out of the particle set "
                   "(the scored windows' clips among them)")
    g.add_argument("--variants", default='{"prior": {}}', help="JSON name -> HiddenLeafPrior.from_clips keywords "
                   "(and \"seq\": SequenceOptions fields of the variant, e.g. {\"solver\": \"lm\"})")
    g.add_argument("--windows", type=int, default=8, help="at most 2 per scored clip")
    g.add_argument("--scored", default=None, help="the scored training clips (indices into the sorted list; "
                   "default 0, 11, 22, 33: bench_sequence_variants.py's); they must be in --exclude")
    g.add_argument("--seed", type=int, default=100)
    g.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.cmd == "fit":
        return fit_main(a)

    from estimators.dog import DogModel, bvh_files, read_motions
    from hgplvm.temporal import TemporalConditional

    dm = DogModel.load(a.model)
    layout = dm.layout
    files = sorted(bvh_files(a.train_clips))
    hold = [int(i) for i in a.holdout.split(",") if i.strip()]
    excl = set(hold) | {int(i) for i in a.exclude.split(",") if i.strip()}
    motions = read_motions(files)
    step = max(1, int(round(motions[0].fps / a.fps)))
    part = particle_sequences(layout, [m for i, m in enumerate(motions) if i not in excl], step)
    Yval = particle_sequences(layout, [motions[i] for i in hold], step)
    n = int(round(4.0 * a.fps))
    wins = [Y[s:s + n] for Y in Yval for s in range(0, Y.shape[0] - n + 1, n)]
    rng = np.random.default_rng(a.seed)
    lo, hi = int(round(0.3 * a.fps)), int(round(1.5 * a.fps))
    segs = {leg: [] for leg in LEGS}
    for leg in LEGS:
        for _ in wins:
            L = int(rng.integers(lo, hi + 1))
            s = int(rng.integers(0, n - L + 1))
            segs[leg].append((s, s + L))
    print(f"particles: {sum(x.shape[0] for x in part)} frames of {len(part)} clips at {a.fps:g} fps; scored: "
          f"{len(wins)} windows of {n} frames from clips {hold}; per leg one segment of {lo}-{hi} frames",
          flush=True)
    settings = json.loads(a.settings) if a.settings else DEFAULT_SETTINGS
    Ytrue = np.concatenate(wins)
    true_pts = fk_points(layout, Ytrue)
    results: dict[str, dict[str, float]] = {}
    seconds: dict[str, float] = {}

    def score(name: str, leg: str, preds: list[np.ndarray]) -> None:
        """``preds``: per window (T, d_leg) predicted leg columns (only the hidden rows matter)."""
        s, e = layout.part_columns[leg]
        Y = Ytrue.copy()
        rows = []
        for w, ((a0, b0), pr) in enumerate(zip(segs[leg], preds, strict=True)):
            Y[w * n + a0:w * n + b0, s:e] = pr[a0:b0]
            rows.extend(range(w * n + a0, w * n + b0))
        rows = np.array(rows)
        pts = leg_points(layout, leg)
        err = np.linalg.norm(fk_points(layout, Y[rows])[:, pts] - true_pts[rows][:, pts], axis=-1).mean() * 1000
        results.setdefault(name, {})[leg] = float(err)
        print(f"    {leg:<16} {name:<26} {err:6.1f} mm", flush=True)

    conds = {}
    for name, kw in settings.items():
        kw = dict(kw)
        tw = float(kw.pop("target_weight", 1.0))
        br = bool(kw.pop("bridge", False))
        t0 = time.perf_counter()
        conds[name] = (TemporalConditional(part, **kw), tw, br)
        seconds[f"temporal:{name}"] = time.perf_counter() - t0
    Ypart = np.concatenate(part)
    for leg in LEGS:
        s, e = layout.part_columns[leg]
        # the leg's own columns linearly interpolated across the gap (held at a window's edge)
        preds = []
        for w, (a0, b0) in zip(wins, segs[leg], strict=True):
            pr = w[:, s:e].copy()
            known = np.ones(w.shape[0], dtype=bool)
            known[a0:b0] = False
            for c in range(pr.shape[1]):
                pr[:, c] = np.interp(np.arange(w.shape[0]), np.flatnonzero(known), pr[known, c])
            preds.append(pr)
        score("interp", leg, preds)
        for name, (tc, tw, br) in conds.items():
            t0 = time.perf_counter()
            preds = []
            for w, (a0, b0) in zip(wins, segs[leg], strict=True):
                obs = np.ones(w.shape, dtype=bool)
                obs[a0:b0, s:e] = False
                mu, _ = tc.predict(w, obs, slice(s, e), target_weight=tw, rows=np.arange(a0, b0),
                                   bridge=br)
                pr = w[:, s:e].copy()
                pr[a0:b0] = mu.numpy()
                preds.append(pr)
            seconds[f"temporal:{name}"] += time.perf_counter() - t0
            score(f"temporal:{name}", leg, preds)
        hidden = np.zeros(layout.num_columns, dtype=bool)
        hidden[s:e] = True
        t0 = time.perf_counter()
        reg = Regressors(Ypart, hidden, k=10, ridge=1.0, pca_dim=27)
        knn = reg.predict(Ytrue)["knn"]
        seconds["knn"] = seconds.get("knn", 0.0) + time.perf_counter() - t0
        score("knn", leg, [knn[w * n:(w + 1) * n] for w in range(len(wins))])
        if len(dm.prior.spec.leaves) > 1:
            from hgplvm.conditional import LeafConditional
            from hgplvm.projection import DEFAULT_CONDITIONAL

            t0 = time.perf_counter()
            prior = dm.prior
            cond = LeafConditional(prior, **DEFAULT_CONDITIONAL)
            k = list(prior.spec.leaves).index(leg)
            B = Ytrue.shape[0]
            hid = torch.zeros(B, len(cond.leaves), dtype=torch.bool)
            hid[:, k] = True
            mk = torch.as_tensor(~hidden)[None].expand(B, -1)
            Yn = torch.where(mk, (torch.as_tensor(Ytrue) - prior.Y_mean) / prior.Y_scale, torch.zeros(()))
            lat0 = {leaf: torch.zeros(B, prior.node(leaf).latent_dim, dtype=torch.float64) for leaf in cond.leaves}
            with torch.no_grad():
                tm = cond.expectation(cond.training_means(leg), lat0, hid, (Yn, mk))
            cols = prior.leaf_columns(leg)
            lc = (tm * prior.Y_scale[cols] + prior.Y_mean[cols]).numpy()
            seconds["leafcond"] = seconds.get("leafcond", 0.0) + time.perf_counter() - t0
            score("leafcond", leg, [lc[w * n:(w + 1) * n] for w in range(len(wins))])

    short = {"back_left_leg": "bL", "front_left_leg": "fL", "back_right_leg": "bR", "front_right_leg": "fR"}
    print(f"\n{'method':<26}{'mean':>7}" + "".join(f"{short[leg]:>7}" for leg in LEGS) + f"{'s':>8}")
    for name, per in results.items():
        per["mean"] = float(np.mean([per[leg] for leg in LEGS]))
        print(f"{name:<26}{per['mean']:7.1f}" + "".join(f"{per[leg]:7.1f}" for leg in LEGS)
              + f"{seconds.get(name, 0.0):8.1f}")
    print("(mm: mean over the leg's joints and end sites at its hidden frames; s: seconds, all legs)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        write_json(portable({"args": vars(a), "mm": results, "seconds": seconds, "windows": len(wins),
                             "settings": settings}), a.json)
    return 0


def fit_main(a: argparse.Namespace) -> int:
    """Windows of 4 training clips (bench/bench_sequence_variants.py's: 4 evenly spaced clips, 2 windows
    each, seed 100), every variant from the same per-frame starts; particles from the other clips."""
    import os

    from estimators.dog import DogModel, bvh_files, read_motions
    from estimators.fit_options import FitOptions
    from estimators.fitting import fit_to_joints
    from estimators.sequence import fit_sequence
    from estimators.temporal_prior import HiddenLeafPrior

    model = DogModel.load(a.model)
    files = sorted(bvh_files(a.train_clips))
    val = ([int(i) for i in a.scored.split(",") if i.strip()] if a.scored
           else [round(i * (len(files) - 1) / 3) for i in range(4)])
    excl = {int(i) for i in a.exclude.split(",") if i.strip()}
    if not set(val) <= excl:
        raise SystemExit(f"the scored clips {val} must be in --exclude (never particles)")
    motions = read_motions(files)
    wins, truths, sims = training_windows(model, [motions[i] for i in val], a.windows, a.seed)
    parts = [m for i, m in enumerate(motions) if i not in excl]
    print(f"{len(wins)} windows of clips {val}; particles from {len(parts)} clips", flush=True)
    fit_to_joints(model, truths[0][:8])  # warm-up
    out: dict = {"windows": [w.name for w in wins], "results": {}, "variants": json.loads(a.variants)}

    def score(name: str, preds: list, secs: float) -> None:
        r = out["results"][name] = window_scores(sims, preds, secs)
        print(f"{name:<28} all {r['all']:6.1f} visible {r['visible']:6.1f} occluded {r['occluded']:6.1f} "
              f"accel {r['accel']:6.1f} fps {r['fps']:6.1f}", flush=True)

    t0 = time.perf_counter()
    starts = [fit_to_joints(model, s.joints, s.confidence, sequence=True, dynamics=False) for s in sims]
    pf = time.perf_counter() - t0
    score("per frame", [r.joints for r in starts], pf)
    t0 = time.perf_counter()
    sm = [fit_to_joints(model, s.joints, s.confidence, sequence=True, dynamics=False, smoothness=3.0) for s in sims]
    score("per frame + smoothing 3", [r.joints for r in sm], time.perf_counter() - t0)
    base = {"fps": 30.0, "dynamics_weight": 0.0}
    variants = {"whole": None, **json.loads(a.variants)}
    whole: list = []
    whole_secs = 0.0
    fitted: dict = {}  # name -> (joints of each window, seconds): for "blend" variants
    for name, kw in variants.items():
        if kw is not None and "blend" in kw:  # the mean of earlier variants' joints (a post-hoc analysis)
            parts_ = kw["blend"]
            missing = [n for n in parts_ if n not in fitted]
            if missing:
                raise SystemExit(f"variant {name}: blend of {missing}, which are not earlier variants")
            preds = [np.mean([fitted[n][0][i] for n in parts_], axis=0) for i in range(len(sims))]
            score(name, preds, sum(fitted[n][1] for n in parts_) + pf)
            continue
        so = dict(base)
        t1 = time.perf_counter()
        kw = None if kw is None else dict(kw)
        query = None if kw is None else kw.pop("query", "start")  # "whole": start from "whole" (2 rounds)
        so.update({} if kw is None else kw.pop("seq", {}))  # SequenceOptions fields of the variant
        if kw is not None:
            so["hidden_prior"] = HiddenLeafPrior.from_clips(model, parts, **kw)
        build = time.perf_counter() - t1
        opt = FitOptions(sequence=True, sequence_options=so)
        t0 = time.perf_counter()
        res = []
        for i, (s, st) in enumerate(zip(sims, starts, strict=True)):
            res.append(fit_sequence(model, s.joints, s.confidence, options=opt,
                                    start=whole[i] if query == "whole" else st))
        if kw is None:
            whole, whole_secs = res, time.perf_counter() - t0
        extra = whole_secs if query == "whole" else 0.0  # the two-round variant pays for the first round
        score(name, [r.joints for r in res], time.perf_counter() - t0 + pf + extra)
        fitted[name] = ([r.joints for r in res], time.perf_counter() - t0 + extra)
        if kw is not None:
            out["results"][name]["build_seconds"] = build
    out["load_average"] = list(os.getloadavg())
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        write_json(portable(out), a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
