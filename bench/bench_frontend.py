"""Keypoint frontend benchmarks: network size and speed, renderer speed, and end to end on renders.

``python bench/bench_frontend.py --part network``
    Parameters and CPU forward time at 256 x 256 (batch 1, one thread, median of ``--repeats``) of
    the paper-size hourglass (2 stacks, width 256; for the 27 MANN points and for RGBD-Dog's 43
    joints) and of the small CPU preset, and the renderer's and crop's time per frame.

``python bench/bench_frontend.py --part e2e --checkpoint runs/frontend/cpu.safetensors``
    Every 20th frame of each MANN *test* clip, rendered from seeded random cameras (Kinect v2
    intrinsics), goes through each frontend: the trained hourglass, the constant (mean-pose)
    predictor (the mean J_3D256 of renders of the *training* clips, decoded through each test image's
    own crop), and the noisy oracle of the evaluation protocol; camera-space MPJPE in mm against the
    rendered labels (21 joints + 6 end sites). ``--fit module:function`` plugs in a fitting callable
    ``fit(joints (N, J, 3), confidence (N, J)) -> (N, J, 3)`` (camera space, metres; frames clip by
    clip, in time) whose output is scored the same way.

``python bench/bench_frontend.py --part e2e --checkpoint runs/frontend/cpu.safetensors --model MODEL``
    The same with the H-GPLVM fit (:class:`estimators.frontend.fit.PriorFit`) of the hourglass's and
    the noisy oracle's joints, clip by clip; ``--fit-sigma``, ``--fit-loss(-scale)``,
    ``--confidence-power``, ``--relative``, ``--min-confidence`` set the hourglass's fit (defaults: the
    choice of ``--part tune``); ``--figure PNG`` draws one test image with the joints projected.

``python bench/bench_frontend.py --part tune --checkpoint ... --model MODEL``
    The hourglass on renders of *training* clips and the fit with a list of option sets: where the
    e2e fit options are chosen (never on the test renders).
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from estimators.frontend.crop import crop_rgbd  # noqa: E402
from estimators.frontend.evaluate import evaluate_frontends  # noqa: E402
from estimators.frontend.hourglass import HourglassConfig, StackedHourglass  # noqa: E402
from estimators.frontend.protocol import (  # noqa: E402
    ConstantFrontend,
    HourglassFrontend,
    NoisyOracleFrontend,
    mann_limbs,
)
from estimators.frontend.synthetic import SyntheticRGBD, mann_poses  # noqa: E402
from tests.conftest import shared_data_dir  # noqa: E402

PARTS = ("spine", "head", "front_left_leg", "front_right_leg", "back_left_leg", "back_right_leg", "tail")


def machine() -> str:
    return f"{platform.machine()}, torch {torch.__version__}, python {platform.python_version()}, {torch.get_num_threads()} torch thread(s)"


def bench_network(repeats: int) -> dict:
    configs = {
        "paper size, 27 MANN points (2 stacks, width 256)": HourglassConfig(num_joints=27),
        "paper size, 43 RGBD-Dog joints (2 stacks, width 256)": HourglassConfig(num_joints=43),
        "cpu preset, 27 points (1 stack, width 64)": HourglassConfig(num_joints=27, num_stacks=1, width=64),
    }
    out = {}
    x = torch.rand(1, 4, 256, 256)
    for name, cfg in configs.items():
        torch.manual_seed(0)
        net = StackedHourglass(cfg).eval()
        times = []
        with torch.no_grad():
            net(x)
            for _ in range(repeats):
                t = time.perf_counter()
                net(x)
                times.append(time.perf_counter() - t)
        out[name] = {"parameters": net.num_parameters(), "forward_s": statistics.median(times)}
        print(f"{name}: {net.num_parameters():,} parameters, forward {1000 * statistics.median(times):.0f} ms (batch 1, 256x256)")
    pool = mann_poses(shared_data_dir() / "mann-dog" / "test", step=100)
    data = SyntheticRGBD(pool)
    n = 64
    t = time.perf_counter()
    frames = data.render(n, seed=0)
    render_s = (time.perf_counter() - t) / n
    t = time.perf_counter()
    crop_rgbd(frames.rgbd, frames.mask)
    crop_s = (time.perf_counter() - t) / n
    print(f"render: {1000 * render_s:.1f} ms/frame (512x424, {pool.body.start.size} ellipsoids), crop: {1000 * crop_s:.1f} ms/frame")
    out["render_s_per_frame"] = render_s
    out["crop_s_per_frame"] = crop_s
    return out


def load_fit(spec: str):
    module, _, name = spec.partition(":")
    if not name:
        raise SystemExit("--fit must be module:function")
    return getattr(importlib.import_module(module), name)


def hourglass_fit_options(args: argparse.Namespace) -> dict:
    """The hourglass's fit options from the command line (chosen with ``--part tune`` on training clips)."""
    sigma = tuple(args.fit_sigma) if len(args.fit_sigma) == 3 else args.fit_sigma[0]
    return {"rotation": "full", "sigma": sigma, "loss": args.fit_loss, "loss_scale": args.fit_loss_scale,
            "min_confidence": args.min_confidence,
            "relative": args.relative, "power": args.confidence_power}


#: The noisy oracle's fit: the protocol's own noise as sigma, the fitting module's defaults otherwise.
ORACLE_FIT = {"rotation": "full", "sigma": (0.02, 0.02, 0.04)}


def part_errors(scores, groups: dict) -> dict:
    return {p: float(np.nanmean(scores.per_joint_mm[list(i)])) for p, i in groups.items()}


def row(name: str, s, parts: dict) -> str:
    return f"{name:32s} {s.mpjpe_mm:7.1f} {s.root_relative_mm:8.1f} {s.median_mm:7.1f} " + " ".join(f"{v:10.1f}" for v in parts.values())


def check_model_points(model, names) -> None:
    from estimators.frontend.fit import model_point_names

    if tuple(names) != model_point_names(model):
        raise SystemExit(f"the model's points {model_point_names(model)} are not the test labels {names}")


def bench_e2e(args: argparse.Namespace) -> dict:
    data_dir = shared_data_dir() / "mann-dog"
    test = SyntheticRGBD(mann_poses(data_dir / "test", step=args.test_step))
    train = SyntheticRGBD(mann_poses(data_dir / "train", step=args.frame_step))
    names = test.label_names
    # constant predictor: the mean target over renders of the training clips
    targets, offsets = [], []
    for i in range(args.mean_batches):
        b = train.training_batch(32, seed=[args.seed, 10_000 + i], keep_frames=True)
        targets.append(b.target)
        f = b.frames
        offsets += [f.joints[k, 0, 2] - np.median(f.rgbd[k, ..., 3][f.mask[k]]) for k in range(len(f.mask))]
    mean = np.concatenate(targets).mean(0)
    root_offset = float(np.mean(offsets))
    frontends = {}
    if args.checkpoint:
        frontends["hourglass"] = HourglassFrontend.from_checkpoint(args.checkpoint, batch_size=8)
        if frontends["hourglass"].joint_names != names:
            raise SystemExit("the checkpoint's joints differ from the test labels")
    frontends["constant mean pose"] = ConstantFrontend(mean, names)
    frontends["mean pose at observed depth"] = ConstantFrontend(mean, names, root_offset=root_offset)
    from estimators.frontend.evaluate import synthetic_truth

    idx = np.arange(test.pool.num_frames)
    truth = synthetic_truth(test, idx, seed=args.seed, batch_size=16)
    frontends["noisy oracle (protocol noise)"] = NoisyOracleFrontend(truth, mann_limbs(names), names, seed=args.seed)
    fit = load_fit(args.fit) if args.fit else None
    fit_options = {}
    if args.model:
        if fit is not None:
            raise SystemExit("give --fit or --model, not both")
        from estimators.dog import DogModel
        from estimators.frontend.fit import PriorFit

        model = DogModel.load(args.model)
        check_model_points(model, names)
        clips = [test.pool.clip[i] for i in idx]  # frames of a clip are consecutive (every test_step-th)
        fit_options = {"noisy oracle (protocol noise)": ORACLE_FIT}
        if "hourglass" in frontends:
            fit_options["hourglass"] = hourglass_fit_options(args)
        fit = {k: PriorFit(model, segments=clips, names=names, progress=not args.no_progress, **v) for k, v in fit_options.items()}
    t = time.perf_counter()
    results = evaluate_frontends(frontends, test, idx, seed=args.seed, batch_size=16, fit=fit, progress=not args.no_progress)
    seconds = time.perf_counter() - t
    out = {"frames": int(idx.size), "clips": len(set(test.pool.clip)), "seconds": seconds, "fit": args.fit or args.model,
           "fit_options": {k: {kk: list(vv) if isinstance(vv, tuple) else vv for kk, vv in v.items()} for k, v in fit_options.items()},
           "root_offset_m": root_offset}
    print(f"test: {idx.size} frames (every {args.test_step}th of {len(set(test.pool.clip))} test clips), seed {args.seed}, {seconds:.0f} s")
    if args.model:
        print(f"fit: {args.model}, " + "; ".join(f"{k}: {v}" for k, v in fit_options.items()))
    groups = mann_limbs(names, PARTS)
    print(f"{'frontend':32s} {'MPJPE':>7s} {'root-rel':>8s} {'median':>7s} " + " ".join(f"{p[:10]:>10s}" for p in PARTS))
    for name, ev in results.items():
        s = ev.scores
        parts = part_errors(s, groups)
        print(row(name, s, parts))
        out[name] = {
            "mpjpe_mm": s.mpjpe_mm,
            "root_relative_mm": s.root_relative_mm,
            "median_mm": s.median_mm,
            "missing_fraction": s.missing_fraction,
            "parts_mm": parts,
            "fitted_mpjpe_mm": ev.fitted_scores.mpjpe_mm if ev.fitted_scores is not None else None,
        }
        if ev.fitted_scores is not None:
            fs = ev.fitted_scores
            fparts = part_errors(fs, groups)
            print(row("  + H-GPLVM fit" if args.model else "  + fit", fs, fparts))
            out[name]["fitted"] = {"mpjpe_mm": fs.mpjpe_mm, "root_relative_mm": fs.root_relative_mm,
                                   "median_mm": fs.median_mm, "missing_fraction": fs.missing_fraction, "parts_mm": fparts}
            if args.model:
                f = fit[name]
                secs = sum(r.seconds for r in f.results)
                flagged = int(sum(r.flagged.sum() for r in f.results))
                out[name]["fitted"].update(seconds=secs, flagged_frames=flagged, failed_segments=len(f.failed))
                print(f"    fit {secs:.0f} s ({idx.size / max(secs, 1e-9):.2f} frames/s), {flagged} flagged frames, "
                      f"{len(f.failed)} unfitted clips, missing {100 * fs.missing_fraction:.1f} %")
            if "noisy oracle" in name:
                # the oracle's missing limb: the fit fills it; score the filled joints alone
                hidden = ~np.isfinite(ev.joints).all(-1)
                if hidden.any():
                    e = np.linalg.norm(ev.fitted - ev.truth, axis=-1)[hidden & np.isfinite(ev.fitted).all(-1)]
                    ev_vis = np.linalg.norm(ev.fitted - ev.truth, axis=-1)[~hidden]
                    out[name]["fitted"]["hidden_joints_mm"] = float(1000 * e.mean())
                    out[name]["fitted"]["visible_joints_mm"] = float(1000 * ev_vis.mean())
                    print(f"    fitted error on the {int((~hidden).sum())} visible joints {1000 * ev_vis.mean():.1f} mm (the raw "
                          f"MPJPE's joints); on the {int(hidden.sum())} hidden (occluded-limb) joints, filled by the fit: {1000 * e.mean():.1f} mm")
        if name == "hourglass":
            conf = ev.confidence
            err = np.linalg.norm(ev.joints - ev.truth, axis=-1)
            lo, hi = conf <= np.median(conf), conf > np.median(conf)
            out[name]["error_low_conf_mm"] = float(1000 * err[lo].mean())
            out[name]["error_high_conf_mm"] = float(1000 * err[hi].mean())
            print(f"  hourglass error by confidence: lower half {1000 * err[lo].mean():.1f} mm, upper half {1000 * err[hi].mean():.1f} mm")
    if fit is None:
        print("fitting: not plugged in (pass --model MODEL or --fit module:function)")
    if args.figure and "hourglass" in results:
        out["figure"] = e2e_figure(args.figure, test, idx, results["hourglass"], args.figure_frame, args.seed)
    if args.save_predictions:
        np.savez(args.save_predictions, **{f"{k}|{a}": getattr(ev, a) for k, ev in results.items()
                                           for a in ("joints", "confidence", "truth", "fitted") if getattr(ev, a) is not None})
    return out


def e2e_figure(path: str, test: SyntheticRGBD, idx: np.ndarray, ev, frame: int, seed: int) -> dict:
    """One test image (colour and depth) with the truth, the hourglass's and the fitted joints projected."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from estimators.frontend.evaluate import score_joints

    b, k = divmod(frame, 16)  # evaluate_frontends renders batch b of 16 with the seed (seed, b)
    sel = idx[16 * b : 16 * (b + 1)]
    frames = test.render(pose_index=sel, seed=[seed, b])
    if not np.allclose(frames.joints[k], ev.truth[frame]):
        raise SystemExit("figure: the re-rendered frame is not the scored one")
    names = test.label_names
    parents = test.pool.parents
    cam = test.camera
    sets = {"truth": (ev.truth[frame], "w"), "hourglass": (ev.joints[frame], "tab:red")}
    if ev.fitted is not None:
        sets["hourglass + H-GPLVM fit"] = (ev.fitted[frame], "tab:cyan")
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.6))
    rows, cols = np.nonzero(frames.mask[k])
    pad = 0.35 * max(np.ptp(rows), np.ptp(cols)) + 10
    axes[0].imshow(frames.rgbd[k, ..., :3])
    for label, (pts, colour) in sets.items():
        uv = cam.project(pts)
        for j, p in enumerate(parents):
            if p >= 0:
                axes[0].plot(uv[[p, j], 0], uv[[p, j], 1], "-", color=colour, lw=1.5, alpha=0.9)
        axes[0].plot(uv[:, 0], uv[:, 1], "o", color=colour, ms=3, label=label)
        # top view: camera x (right) against depth z (away from the camera)
        for j, p in enumerate(parents):
            if p >= 0:
                axes[1].plot(pts[[p, j], 0], pts[[p, j], 2], "-", color="k" if colour == "w" else colour, lw=1.5)
        axes[1].plot(pts[:, 0], pts[:, 2], "o", color="k" if colour == "w" else colour, ms=3,
                     label=label if colour != "w" else "truth (black)")
    axes[0].set_xlim(cols.min() - pad, cols.max() + pad)
    axes[0].set_ylim(rows.max() + pad, rows.min() - pad)
    axes[0].set_title("image (colour), joints projected", fontsize=9)
    axes[0].set_axis_off()
    axes[1].set_aspect("equal")
    axes[1].set_xlabel("camera x (m)")
    axes[1].set_ylabel("depth z (m)")
    axes[1].set_title("top view (camera x against depth)", fontsize=9)
    axes[1].legend(loc="best", fontsize=8)
    errs = {}
    for label, (pts, _) in sets.items():
        if label != "truth":
            errs[label] = score_joints(pts[None], ev.truth[frame][None]).mpjpe_mm
    clip = test.pool.clip[idx[frame]]
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"test clip {clip}, frame {int(test.pool.frame[idx[frame]])} (test image {frame}): "
                 + ", ".join(f"{k} {v:.0f} mm" for k, v in errs.items()) + f"; {len(names)} points", fontsize=10)
    fig.tight_layout()
    tmp = Path(path).with_suffix(".tmp.png")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    print(f"figure: {path} (test image {frame}: " + ", ".join(f"{k} {v:.1f} mm" for k, v in errs.items()) + ")")
    return {"path": path, "frame": frame, "mpjpe_mm": errs}


def tune_frames(args: argparse.Namespace) -> tuple[SyntheticRGBD, np.ndarray]:
    """Every ``test_step``-th frame (offset by half a step) of ``--tune-clips`` training clips spread over the
    34, at most ``--tune-per-clip`` frames each."""
    pool = mann_poses(shared_data_dir() / "mann-dog" / "train", step=args.test_step // 2)
    clips = list(dict.fromkeys(pool.clip))
    chosen = clips[:: max(1, len(clips) // args.tune_clips)][: args.tune_clips]
    idx = [np.flatnonzero(np.array(pool.clip) == c)[1::2][: args.tune_per_clip] for c in chosen]
    return SyntheticRGBD(pool), np.concatenate(idx)


def bench_tune(args: argparse.Namespace) -> dict:
    """Hourglass on renders of *training* clips, then the H-GPLVM fit with several options: the choice of the
    e2e fit options (never made on the test renders)."""
    from estimators.dog import DogModel
    from estimators.frontend.evaluate import score_joints
    from estimators.frontend.fit import PriorFit

    if not (args.checkpoint and args.model):
        raise SystemExit("--part tune needs --checkpoint and --model")
    data, idx = tune_frames(args)
    names = data.label_names
    model = DogModel.load(args.model)
    check_model_points(model, names)
    hg = HourglassFrontend.from_checkpoint(args.checkpoint, batch_size=8)
    ev = evaluate_frontends({"hourglass": hg}, data, idx, seed=args.seed + 1, batch_size=16, progress=not args.no_progress)["hourglass"]
    clips = [data.pool.clip[i] for i in idx]
    d = ev.joints - ev.truth
    err = np.linalg.norm(d, axis=-1)
    rms = np.sqrt((d**2).mean((0, 1)))
    out = {"frames": int(idx.size), "clips": sorted(set(clips)), "hourglass_mm": score_joints(ev.joints, ev.truth).mpjpe_mm,
           "bias_mm": (1000 * d.mean((0, 1))).tolist(), "rms_mm": (1000 * rms).tolist()}
    print(f"tune: {idx.size} frames of {len(set(clips))} training clips ({', '.join(sorted(set(clips)))}), render seed {args.seed + 1}")
    print(f"hourglass {out['hourglass_mm']:.1f} mm; error x/y/z: bias {np.round(1000 * d.mean((0, 1)), 1)} mm, "
          f"rms {np.round(1000 * rms, 1)} mm; root-centred rms {np.round(1000 * np.sqrt(((d - d[:, :1]) ** 2).mean((0, 1))), 1)} mm")
    q = np.quantile(ev.confidence, [0.25, 0.5, 0.75])
    for lo, hi in zip([-np.inf, *q], [*q, np.inf], strict=True):
        m = (ev.confidence > lo) & (ev.confidence <= hi)
        print(f"  confidence ({lo:.3f}, {hi:.3f}]: error {1000 * err[m].mean():.1f} mm")
    out["confidence_quartiles"] = q.tolist()
    for p, i in mann_limbs(names, PARTS).items():
        i = list(i)
        print(f"  {p:16s} mean confidence {ev.confidence[:, i].mean():.3f}, error {1000 * err[:, i].mean():.1f} mm, "
              f"corr(conf, error) {np.corrcoef(ev.confidence[:, i].ravel(), err[:, i].ravel())[0, 1]:+.2f}")
    print(f"  all points: corr(conf, error) {np.corrcoef(ev.confidence.ravel(), err.ravel())[0, 1]:+.2f}")
    r = tuple(float(v) for v in np.round(rms, 3))
    configs = {
        "fitting defaults (15 mm, huber 4)": {},
        "sigma = hourglass rms, huber 4": {"sigma": r},
        "sigma = hourglass rms, huber 1.5": {"sigma": r, "loss_scale": 1.5},
        "sigma = hourglass rms, geman-mcclure 2": {"sigma": r, "loss": "geman_mcclure", "loss_scale": 2.0},
        "sigma = hourglass rms, huber 1.5, conf > q25": {"sigma": r, "loss_scale": 1.5, "min_confidence": float(q[0])},
        "sigma = hourglass rms, huber 1.5, conf > median": {"sigma": r, "loss_scale": 1.5, "min_confidence": float(q[1])},
        "sigma = 2 x hourglass rms, huber 1.5": {"sigma": tuple(2 * v for v in r), "loss_scale": 1.5},
        "relative confidences": {"relative": True},
        "uniform weights (confidence ignored)": {"power": 0.0},
        "relative, sigma (15, 15, 35) mm": {"relative": True, "sigma": (0.015, 0.015, 0.035)},
        "relative, sigma (15, 15, 100) mm": {"relative": True, "sigma": (0.015, 0.015, 0.1)},
        "relative, sigma = hourglass rms": {"relative": True, "sigma": r},
        "relative, conf > q25": {"relative": True, "min_confidence": float(q[0])},
        "relative, squared loss": {"relative": True, "loss": "squared"},
        "relative, sigma 30 mm": {"relative": True, "sigma": 0.03},
        "relative, sigma 60 mm": {"relative": True, "sigma": 0.06},
        "uniform, sigma = hourglass rms": {"power": 0.0, "sigma": r},
        "uniform, sigma = hourglass rms, huber 1.5": {"power": 0.0, "sigma": r, "loss_scale": 1.5},
        "uniform, squared loss": {"power": 0.0, "loss": "squared"},
        "uniform, sigma 60 mm": {"power": 0.0, "sigma": 0.06},
        "uniform, free root": {"power": 0.0, "free": "root"},
        "uniform, prior weight 4": {"power": 0.0, "prior_weight": 4.0},
        "uniform, sigma = hourglass rms, no sequence starts": {"power": 0.0, "sigma": r, "sequence": False},
        "uniform, sigma (rms x, rms y, 0.5 m)": {"power": 0.0, "sigma": (r[0], r[1], 0.5)},
        "uniform, sigma (rms x, rms y, 2 m)": {"power": 0.0, "sigma": (r[0], r[1], 2.0)},
        "uniform, sigma = hourglass rms, 8 starts": {"power": 0.0, "sigma": r, "starts": 8, "candidates": 32},
    }
    if args.tune_configs:
        keep = [int(i) for i in args.tune_configs.split(",")]
        configs = {f"{i}: {k}": v for i, (k, v) in enumerate(configs.items()) if i in keep}
    else:
        configs = {f"{i}: {k}": v for i, (k, v) in enumerate(configs.items())}
    groups = mann_limbs(names, PARTS)
    for name, opt in configs.items():
        print(f"  {name}: {opt}")
    print(f"{'fit of the hourglass output':48s} {'MPJPE':>7s} {'root-rel':>8s} " + " ".join(f"{p[:10]:>10s}" for p in PARTS) + "  seconds")
    print(f"{'(no fit)':48s} {score_joints(ev.joints, ev.truth).mpjpe_mm:7.1f} {score_joints(ev.joints, ev.truth).root_relative_mm:8.1f} "
          + " ".join(f"{v:10.1f}" for v in part_errors(score_joints(ev.joints, ev.truth), groups).values()))
    out["configs"] = {}
    for name, opt in configs.items():
        opt = {"rotation": "full", **opt}
        f = PriorFit(model, segments=clips, names=names, **opt)
        t = time.perf_counter()
        s = score_joints(f(ev.joints, ev.confidence), ev.truth)
        secs = time.perf_counter() - t
        parts = part_errors(s, groups)
        print(f"{name:48s} {s.mpjpe_mm:7.1f} {s.root_relative_mm:8.1f} " + " ".join(f"{v:10.1f}" for v in parts.values()) + f"  {secs:7.0f}", flush=True)
        out["configs"][name] = {"options": {k: list(v) if isinstance(v, tuple) else v for k, v in opt.items()},
                                "mpjpe_mm": s.mpjpe_mm, "root_relative_mm": s.root_relative_mm, "parts_mm": parts, "seconds": secs}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("network", "e2e", "tune", "all"), default="all")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--fit", default=None, help="module:function fitting callable")
    ap.add_argument("--model", default=None, help="trained DogModel (H-GPLVM) to fit to the hourglass and the oracle")
    # hourglass fit defaults: chosen with --part tune on training-clip renders for runs/frontend/cpu.safetensors
    # (sigma = that network's per-axis RMS error there; uniform weights), see bench/RESULTS.md
    ap.add_argument("--fit-sigma", type=float, nargs="+", default=[0.089, 0.074, 0.175],
                    help="hourglass fit: sigma (m), 1 or 3 values (x, y, z)")
    ap.add_argument("--fit-loss", default="huber")
    ap.add_argument("--fit-loss-scale", type=float, default=4.0)
    ap.add_argument("--min-confidence", type=float, default=0.0)
    ap.add_argument("--relative", action="store_true", help="hourglass fit: per-frame relative confidences")
    ap.add_argument("--confidence-power", type=float, default=0.0,
                    help="hourglass fit: weights = confidence ** power (0: uniform; 1: the confidences)")
    ap.add_argument("--tune-clips", type=int, default=4, help="--part tune: training clips")
    ap.add_argument("--tune-per-clip", type=int, default=24, help="--part tune: frames per clip")
    ap.add_argument("--tune-configs", default=None, help="--part tune: comma-separated config numbers to run")
    ap.add_argument("--figure", default=None, help="e2e: PNG of one test image with the joints projected")
    ap.add_argument("--figure-frame", type=int, default=0, help="e2e: the test image of --figure")
    ap.add_argument("--save-predictions", default=None, help="e2e: write every frontend's joints to this .npz")
    ap.add_argument("--test-step", type=int, default=20, help="every n-th frame of each test clip")
    ap.add_argument("--frame-step", type=int, default=5, help="training clips' frame step for the mean pose")
    ap.add_argument("--mean-batches", type=int, default=8, help="32-image batches averaged for the mean pose")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"machine: {machine()}")
    out = {"machine": machine()}
    if args.part in ("network", "all"):
        out["network"] = bench_network(args.repeats)
    if args.part in ("e2e", "all"):
        out["e2e"] = bench_e2e(args)
    if args.part == "tune":
        out["tune"] = bench_tune(args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
