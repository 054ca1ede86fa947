"""Calibration and throughput of the emcee pose posterior (estimators.sampling).

Calibration: frames of the shared MANN **test** clips (every 20th frame of each clip as in
docs/evaluation.md, then an even subsample of ``--frames-per-clip`` per clip), simulated network output
with the protocol's noise (rigid transform per clip, 20 mm on camera x/y, 40 mm on z, one leg occluded in
30 % of frames) but **no outliers** (the likelihood is Gaussian). The likelihood's noise scale is the
simulated one (0.02, 0.02, 0.04) m. For every configuration the fraction of true points (21 joints + 6 end
sites) inside their 90 % credible region is reported, per part and for visible and occluded points:
``ellipsoid`` = the sample covariance's 90 % ellipsoid (Mahalanobis radius^2 <= chi2_3(0.9)) around the
sample mean; ``axes`` = the share of coordinates inside their central 90 % per-axis intervals.

Configurations: ``lco`` (the default and the headline: the prior's error measured **leave-clips-out**,
:func:`estimators.sampling.leave_clips_out_model_error`: ``--folds`` fold models, fold ``k`` trained like
the model under test on the training clips ``i % K != k`` (frames scaled to keep the spacing), each fitted
to the clips it left out), ``none`` (the decoded pose is the pose: the prior taken as exact), ``gp`` (the
leaf GPs' own predictive feature variance, linearised) and ``within`` (the error measured on held-out
frames *inside* the model's own training clips, half-way between its training frames: the earlier,
over-confident estimate). Only the training clips enter any model error; the test clips reach nothing but
the final scoring.

Throughput: seconds per 1000 ensemble steps for one frame (32 walkers, ``free="root"``: 7 parameters;
and ``free="all"`` with 64 walkers), and per frame when ``--frames-per-clip`` frames of all clips are
sampled in lockstep.

Run::

    python bench/bench_sampling.py --model runs/sampling/dog1000.safetensors --fold-dir runs/sampling/folds

(models missing there are trained first: 1000 frames, 150 L-BFGS iterations, lengthscale floor 0.3, as
``hgplvm train --frames 1000 --iters 150``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mann-dog"


def held_out_training_frames(motions, num_frames: int, count: int):
    """Frames of the training clips half-way between the frames ``train_dog_model(num_frames=...)`` takes."""
    from skeleton import Motion

    lengths = np.array([m.num_frames for m in motions])
    total = int(lengths.sum())
    pick = np.unique(np.round(np.linspace(0, total - 1, num_frames)).astype(np.int64))
    half = pick[:-1] + np.diff(pick) // 2
    half = half[~np.isin(half, pick)]
    half = half[np.round(np.linspace(0, len(half) - 1, min(count, len(half)))).astype(np.int64)]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    out = []
    for m, s, n in zip(motions, starts, lengths, strict=True):
        idx = half[(half >= s) & (half < s + n)] - s
        if idx.size:
            jt = None if m.joint_translations is None else m.joint_translations[idx]
            out.append(Motion(m.skeleton, m.rotations[idx], m.root_translation[idx], jt, fps=m.fps, name=m.name))
    return out, pick, half


def calibration_table(res, sim, parts: np.ndarray, level: float = 0.9) -> dict:
    ins = res.inside(sim.truth, level)  # (T, P)
    axes = res.inside(sim.truth, level, region="axes")  # (T, P, 3)
    occ = sim.occluded
    err = np.linalg.norm(res.joint_mean - sim.truth, axis=-1) * 1000
    spread = res.joint_spread * 1000
    rows = {}

    def row(mask: np.ndarray) -> dict:
        if not mask.any():
            return {"n": 0}
        return {"n": int(mask.sum()), "ellipsoid": float(ins[mask].mean()), "axes": float(axes[mask].mean()),
                "error_mm": float(err[mask].mean()), "spread_mm": float(spread[mask].mean())}

    rows["all"] = row(np.ones_like(occ))
    rows["visible"] = row(~occ)
    rows["occluded"] = row(occ)
    for p in dict.fromkeys(parts.tolist()):
        rows[p] = row(np.broadcast_to(parts == p, occ.shape))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/sampling/dog1000.safetensors",
                    help="trained DogModel (trained here on --train-frames training frames when missing)")
    ap.add_argument("--train-frames", type=int, default=1000, help="frames of the model when trained here")
    ap.add_argument("--train-iters", type=int, default=150, help="L-BFGS iterations of models trained here")
    ap.add_argument("--frames-per-clip", type=int, default=5)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--burn", type=int, default=200)
    ap.add_argument("--walkers", type=int, default=64)
    ap.add_argument("--configs", nargs="+", default=["none", "lco"], choices=("none", "gp", "within", "lco", "stored"),
                    help="stored: the model error in the --model file (made by `hgplvm train`)")
    ap.add_argument("--tree-variance", default="map", choices=("map", "exact"))
    ap.add_argument("--folds", type=int, default=5, help="leave-clips-out folds over the training clips")
    ap.add_argument("--use-folds", type=int, nargs="+", default=None, help="folds to use (default all)")
    ap.add_argument("--fold-dir", default="runs/sampling/folds",
                    help="fold models fold<k>of<K>.safetensors (trained here when missing)")
    ap.add_argument("--fold-every", type=int, default=10, help="every n-th frame of the left-out clips")
    ap.add_argument("--model-error-file", default=None,
                    help="the lco model error (.npz): read when it exists, else measured and written there")
    ap.add_argument("--model-error-only", action="store_true",
                    help="only measure (and cache) the lco model error of the folds, then stop")
    ap.add_argument("--held-out", type=int, default=300, help="'within': held-out frames inside training clips")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--occlusion-rate", type=float, default=None,
                    help="share of frames with one leg occluded (default: the protocol's 0.30)")
    ap.add_argument("--throughput-steps", type=int, default=300)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--json", default=None, help="write every figure as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from estimators.dog import DogModel, read_motions, train_dog_model
    from estimators.evaluate import subsample_clips
    from estimators.sampling import (
        ModelErrorCovariance,
        estimate_model_error,
        leave_clips_out_folds,
        leave_clips_out_model_error,
        sample_pose_posterior,
    )
    from estimators.simulate import NOISE_PRESETS, point_parts, simulate_network, with_overrides
    from skeleton import dogs

    out: dict = {"machine": f"{platform.machine()}, {torch.get_num_threads()} torch thread, python "
                            f"{platform.python_version()}, torch {torch.__version__}",
                 "args": vars(args)}
    t_all = time.perf_counter()
    train_files = sorted((DATA / "train").glob("*.bvh"))
    train_clips = read_motions(train_files)
    mp = Path(args.model)
    recipe = {"max_iter": args.train_iters, "model_options": {"lengthscale_floor": 0.3}, "seed": 0}
    if mp.is_file():
        model = DogModel.load(mp)
    else:
        print(f"training the dog model on {args.train_frames} frames ({args.train_iters} L-BFGS steps) ...",
              flush=True)
        model = train_dog_model(train_clips, num_frames=args.train_frames, **recipe)
        mp.parent.mkdir(parents=True, exist_ok=True)
        model.save(mp)
    n_train = int(model.prior.num_frames)
    print(f"model: {mp} ({n_train} training frames, info {model.info.get('iterations')} iterations)")
    sk = model.skeleton
    parts = point_parts(dogs.MANN_PARTS, sk.names, sk.end_site_parents)

    noise = with_overrides(NOISE_PRESETS["default"], outlier_rate=0.0)
    sigma = (noise.sigma_xy, noise.sigma_xy, noise.sigma_z)

    def lco_error():
        mf = Path(args.model_error_file) if args.model_error_file else None
        if mf is not None and mf.is_file():
            me = ModelErrorCovariance.load(mf)
            print(f"lco model error read from {mf}", flush=True)
            return me
        K = args.folds
        total = sum(m.num_frames for m in train_clips)
        fold_models = []
        for k in args.use_folds if args.use_folds is not None else range(K):
            fp = Path(args.fold_dir) / f"fold{k}of{K}.safetensors"
            if not fp.is_file():
                kept = [m for i, m in enumerate(train_clips) if i % K != k]
                n = round(n_train * sum(m.num_frames for m in kept) / total)
                print(f"training fold model {k}/{K} on {n} frames of {len(kept)} clips ...", flush=True)
                t1 = time.perf_counter()
                fm = train_dog_model(kept, num_frames=n, **recipe)
                fp.parent.mkdir(parents=True, exist_ok=True)
                fm.save(fp)
                print(f"  {time.perf_counter() - t1:.0f} s", flush=True)
            fold_models.append(fp)
        t1 = time.perf_counter()
        per_fold = []
        for fp in fold_models:  # each fold's measurement is cached beside its model
            cache = fp.with_name(fp.name.replace(".safetensors", f".error_every{args.fold_every}.npz"))
            if cache.is_file():
                per_fold.append(ModelErrorCovariance.load(cache))
                continue
            t2 = time.perf_counter()
            e = leave_clips_out_model_error(leave_clips_out_folds([fp], train_clips, every=args.fold_every),
                                            sigma=sigma)
            e.save(cache)
            per_fold.append(e)
            print(f"  fold {fp.name}: {e.info['frames']} frames of the clips {e.info['clips']}: seen "
                  f"{e.info['mean_error_mm']:.1f} mm, hidden leg {e.info['occluded']['mean_error_mm']:.1f} mm "
                  f"({time.perf_counter() - t2:.0f} s)", flush=True)
        me = ModelErrorCovariance.pool(per_fold)
        me.info["method"] = f"leave-clips-out, {len(per_fold)} fold(s)"
        secs = time.perf_counter() - t1
        me.info["seconds"] = secs
        if mf is not None:
            me.save(mf)
        print(f"lco model error: {len(per_fold)} fold model(s) ({[str(f) for f in fold_models]}), each fitted to the "
              f"training clips it left out, every {args.fold_every}th frame: {me.info['frames']} frames of "
              f"{len(me.info['clips'])} clips, {secs:.0f} s", flush=True)
        return me

    if args.model_error_only:
        lco_error()
        return 0

    # --- test frames and simulated network output (seeded per clip)
    clips = read_motions(DATA / "test")
    sub = subsample_clips(clips, 20)
    noise = with_overrides(NOISE_PRESETS["default"], outlier_rate=0.0)
    if args.occlusion_rate is not None:
        noise = with_overrides(noise, occlusion_rate=args.occlusion_rate)
    sims, names = [], []
    for i, m in enumerate(sub):
        pos = m.positions(include_end_sites=True)
        take = np.unique(np.round(np.linspace(0, pos.shape[0] - 1, args.frames_per_clip)).astype(np.int64))
        # simulate the whole clip (one rigid transform per clip), keep the subsample
        s = simulate_network(pos, parts, noise, seed=1000 * args.seed + i)
        sims.append((s, take))
        names.append(m.name)
    X = np.concatenate([s.joints[t] for s, t in sims])
    C = np.concatenate([s.confidence[t] for s, t in sims])
    from types import SimpleNamespace

    sim = SimpleNamespace(truth=np.concatenate([s.truth[t] for s, t in sims]),
                          occluded=np.concatenate([s.occluded[t] for s, t in sims]))
    T = X.shape[0]
    print(f"test frames: {T} ({args.frames_per_clip} per clip of {len(clips)} test clips, from every 20th frame); "
          f"{int(sim.occluded.any(1).sum())} frames with an occluded leg, {int(sim.occluded.sum())} occluded points",
          flush=True)
    out["frames"] = {"total": T, "per_clip": args.frames_per_clip, "clips": names,
                     "occluded_frames": int(sim.occluded.any(1).sum()), "occluded_points": int(sim.occluded.sum())}

    # --- MAP fit once (shared by every configuration)
    from estimators.fitting import fit_to_joints

    t0 = time.perf_counter()
    fit = fit_to_joints(model, X, C, free="all", loss="squared", sigma=sigma)
    out["fit_seconds"] = time.perf_counter() - t0
    fit_err = np.linalg.norm(fit.joints - sim.truth, axis=-1) * 1000
    print(f"MAP fit of {T} frames: {out['fit_seconds']:.1f} s; MPJPE of fit_to_joints' pose: visible "
          f"{fit_err[~sim.occluded].mean():.1f} mm, occluded {fit_err[sim.occluded].mean():.1f} mm", flush=True)

    results = {}
    results: dict = {}
    errors: dict = {}  # the measured model errors, for the throughput runs
    for cfg in args.configs:
        me = cfg
        if cfg in ("within", "lco", "stored"):
            t0 = time.perf_counter()
            if cfg == "stored":
                if model.model_error is None:
                    raise SystemExit(f"--configs stored: {mp} stores no model error (train it with hgplvm train)")
                me = model.model_error
                print(f"stored model error of {mp}: {me.info.get('method')}, {me.info.get('fold_recipe')}", flush=True)
            elif cfg == "within":
                held, pick, half = held_out_training_frames(train_clips, n_train, args.held_out)
                me = estimate_model_error(model, held, sigma=sigma, allow_training_clips=True)
                print(f"within-clip model error from {me.info['frames']} held-out frames of the training clips "
                      f"(half-way between the model's training frames, none of them trained on)", flush=True)
            else:
                me = lco_error()
            print(f"  [{cfg}] seen points: mean error {me.info['mean_error_mm']:.1f} mm; one leg hidden in turn: "
                  f"hidden points {me.info['occluded']['mean_error_mm']:.1f} mm, the points still seen RMS "
                  f"{', '.join(f'{v:.1f}' for v in me.info['hidden_seen_rms_mm'])} mm (the same points with all "
                  f"seen: {', '.join(f'{v:.1f}' for v in me.info['clean_seen_rms_mm'])} mm); "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
            errors[cfg] = me
            out.setdefault("model_error", {})[cfg] = {
                "frames": me.info["frames"], "clips": me.info["clips"], "mean_error_mm": me.info["mean_error_mm"],
                "point_rms_mm": me.info["point_rms_mm"], "occluded": me.info["occluded"],
                "hidden_seen_rms_mm": me.info["hidden_seen_rms_mm"],
                "clean_seen_rms_mm": me.info["clean_seen_rms_mm"], "seconds": time.perf_counter() - t0}
        t0 = time.perf_counter()
        res = sample_pose_posterior(model, X, C, fit=fit, sigma=sigma, free="all", tree_variance=args.tree_variance,
                                    model_error=me, walkers=args.walkers, steps=args.steps, burn=args.burn,
                                    seed=args.seed, progress=sys.stderr.isatty())
        wall = time.perf_counter() - t0
        tab = calibration_table(res, sim, parts)
        diag = {"seconds": wall, "sampling_seconds": res.info["sampling_seconds"],
                "sampling_cpu_seconds": res.info["sampling_cpu_seconds"],
                "acceptance": float(res.mean_acceptance.mean()),
                "tau_median": float(np.median(res.autocorr_time)), "tau_max": float(res.autocorr_time.max()),
                "ess_min_median": float(np.median(res.effective_sample_size.min(1))),
                "reliable_frames": int(res.autocorr_reliable.sum()), "joint_samples": res.info["joint_samples"]}
        results[cfg] = {"table": tab, "diagnostics": diag}
        print(f"\n[{cfg}] {res.num_walkers} walkers x {args.steps} steps (burn {args.burn}), {wall:.0f} s wall, "
              f"sampling {res.info['sampling_seconds']:.0f} s wall / {res.info['sampling_cpu_seconds']:.0f} s CPU; "
              f"acceptance {diag['acceptance']:.2f}, tau median {diag['tau_median']:.0f} (max "
              f"{diag['tau_max']:.0f}) steps, median over frames of the min ESS {diag['ess_min_median']:.0f}, "
              f"chains > 50 tau: {diag['reliable_frames']}/{T}")
        print(f"  {'points':<16}{'n':>6}{'ellipsoid':>11}{'axes':>8}{'error mm':>10}{'spread mm':>11}")
        for k, r in tab.items():
            if r["n"]:
                print(f"  {k:<16}{r['n']:>6}{r['ellipsoid']:>11.3f}{r['axes']:>8.3f}{r['error_mm']:>10.1f}"
                      f"{r['spread_mm']:>11.1f}")
        sys.stdout.flush()
    out["calibration"] = results

    if not args.skip_throughput:
        one = X[:1], C[:1]
        tp = {}
        runs = [("root", 32, "none"), ("all", 64, "none")]
        if errors:
            runs += [("root", 32, k) for k in errors] + [("all", 64, k) for k in errors]
        for free, walkers, mek in runs:
            f1 = fit_to_joints(model, *one, free=free, loss="squared", sigma=sigma)
            r = sample_pose_posterior(model, *one, fit=f1, sigma=sigma, free=free, tree_variance="map",
                                      model_error=errors.get(mek, "none"),
                                      walkers=walkers, steps=args.throughput_steps, burn=0, seed=1)
            tp[f"{free}_{walkers}_{mek}"] = {"wall": r.info["seconds_per_1000_steps"],
                                             "cpu": r.info["cpu_seconds_per_1000_steps"]}
            print(f"throughput [{mek}], one frame, free={free!r}, {walkers} walkers, {r.num_parameters} parameters: "
                  f"{r.info['seconds_per_1000_steps']:.1f} s wall ({r.info['cpu_seconds_per_1000_steps']:.1f} s CPU) "
                  f"per 1000 ensemble steps ({args.throughput_steps} steps timed)", flush=True)
        if args.configs:
            cfg = args.configs[0]
            s = results[cfg]["diagnostics"]["sampling_seconds"]
            c = results[cfg]["diagnostics"]["sampling_cpu_seconds"]
            tp["lockstep_per_frame"] = {"wall": s / (args.steps * T) * 1000, "cpu": c / (args.steps * T) * 1000}
            print(f"lockstep, {T} frames x {args.walkers} walkers ([{cfg}] run): {s / args.steps * 1000:.0f} s wall "
                  f"({c / args.steps * 1000:.0f} s CPU) per 1000 steps for all frames, "
                  f"{tp['lockstep_per_frame']['wall']:.2f} s wall ({tp['lockstep_per_frame']['cpu']:.2f} s CPU) per frame")
        out["throughput_s_per_1000_steps"] = tp
    out["total_seconds"] = time.perf_counter() - t_all
    print(f"total {out['total_seconds']:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
