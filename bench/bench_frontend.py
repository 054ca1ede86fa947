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
    t = time.perf_counter()
    results = evaluate_frontends(frontends, test, idx, seed=args.seed, batch_size=16, fit=fit, progress=not args.no_progress)
    seconds = time.perf_counter() - t
    out = {"frames": int(idx.size), "clips": len(set(test.pool.clip)), "seconds": seconds, "fit": args.fit or None,
           "root_offset_m": root_offset}
    print(f"test: {idx.size} frames (every {args.test_step}th of {len(set(test.pool.clip))} test clips), seed {args.seed}, {seconds:.0f} s")
    groups = mann_limbs(names, PARTS)
    header = f"{'frontend':32s} {'MPJPE':>7s} {'root-rel':>8s} {'median':>7s} " + " ".join(f"{p[:10]:>10s}" for p in PARTS)
    print(header + (f" {'fitted':>7s}" if fit else ""))
    for name, ev in results.items():
        s = ev.scores
        parts = {p: float(np.nanmean(s.per_joint_mm[list(idx)])) for p, idx in groups.items()}
        row = f"{name:32s} {s.mpjpe_mm:7.1f} {s.root_relative_mm:8.1f} {s.median_mm:7.1f} " + " ".join(f"{v:10.1f}" for v in parts.values())
        if fit:
            row += f" {ev.fitted_scores.mpjpe_mm:7.1f}"
        print(row)
        out[name] = {
            "mpjpe_mm": s.mpjpe_mm,
            "root_relative_mm": s.root_relative_mm,
            "median_mm": s.median_mm,
            "missing_fraction": s.missing_fraction,
            "parts_mm": parts,
            "fitted_mpjpe_mm": ev.fitted_scores.mpjpe_mm if fit else None,
        }
        if name == "hourglass":
            conf = ev.confidence
            err = np.linalg.norm(ev.joints - ev.truth, axis=-1)
            lo, hi = conf <= np.median(conf), conf > np.median(conf)
            out[name]["error_low_conf_mm"] = float(1000 * err[lo].mean())
            out[name]["error_high_conf_mm"] = float(1000 * err[hi].mean())
            print(f"  hourglass error by confidence: lower half {1000 * err[lo].mean():.1f} mm, upper half {1000 * err[hi].mean():.1f} mm")
    if not fit:
        print("fitting: not plugged in (pass --fit module:function)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("network", "e2e", "all"), default="all")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--fit", default=None, help="module:function fitting callable")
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
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
