"""Command line of the keypoint frontend: ``hgplvm frontend train|predict|render|evaluate``.

``add_frontend_commands(subparsers)`` adds the ``frontend`` command to an argparse parser (the
project's ``hgplvm`` command); ``python -m estimators.frontend.cli ...`` runs the same commands alone.

- ``train``: train a stacked hourglass on renders of BVH clips (resumable from ``--out``);
- ``predict``: joints of the images in an ``.npz`` (``rgbd`` (N, H, W, 4), ``mask`` (N, H, W),
  optional ``camera`` = fx, fy, cx, cy, width, height) to an ``.npz`` (``joints``, ``confidence``,
  ``clipped``, ``joint_names``);
- ``render``: render BVH frames from random cameras to such an image ``.npz`` (with the labels);
- ``evaluate``: rendered test frames -> network -> camera-space MPJPE, next to the constant
  (mean-pose) predictor.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._files import savez_atomic

__all__ = ["add_frontend_commands", "main"]


def _bvh_files(paths: Sequence[str]) -> list[Path]:
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(p.glob("*.bvh"))
        elif p.is_file():
            files.append(p)
        else:
            raise SystemExit(f"frontend: no such file or folder: {p}")
    if not files:
        raise SystemExit(f"frontend: no BVH files in {list(paths)}")
    return files


def _camera(args: argparse.Namespace):
    from .camera import PinholeCamera

    if getattr(args, "intrinsics", None):
        fx, fy, cx, cy, w, h = args.intrinsics
        return PinholeCamera(fx, fy, cx, cy, int(w), int(h))
    return PinholeCamera()


def _threads(args: argparse.Namespace) -> None:
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)


def _cmd_train(args: argparse.Namespace) -> int:
    from .hourglass import HourglassConfig
    from .synthetic import SyntheticRGBD, mann_poses
    from .train import FrontendTrainer, TrainConfig

    _threads(args)
    pool = mann_poses(_bvh_files(args.data), step=args.frame_step, progress=not args.no_progress)
    data = SyntheticRGBD(pool, _camera(args))
    config = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        optimiser=args.optimiser,
        lr=args.lr,
        heatmap_weight=args.heatmap_weight,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        validate_every=args.validate_every,
    )
    network = HourglassConfig(num_stacks=args.stacks, depth=args.depth, width=args.width, num_blocks=args.blocks)
    validation = data.training_batch(args.batch_size, seed=[args.seed, 0]) if args.validate_every else None
    trainer = FrontendTrainer(
        data, config, network=network, checkpoint=args.out, resume=not args.no_resume, device=args.device,
        validation=validation,
    )
    print(
        f"frontend train: {pool.num_frames} poses, {trainer.model.num_parameters():,} parameters, "
        f"device {trainer.device}, from step {trainer.step} to {config.steps}",
        file=sys.stderr,
    )
    states = trainer.run(progress=not args.no_progress)
    if states:
        last = states[-1]
        print(json.dumps({"step": last.step, "loss": last.loss, "validation": last.validation, "checkpoint": str(args.out)}))
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from .camera import PinholeCamera
    from .protocol import HourglassFrontend, save_joints

    _threads(args)
    frontend = HourglassFrontend.from_checkpoint(args.checkpoint, device=args.device, batch_size=args.batch_size)
    with np.load(args.input, allow_pickle=False) as f:
        for key in ("rgbd", "mask"):
            if key not in f:
                raise SystemExit(f"frontend predict: {args.input} has no {key!r} array")
        rgbd, mask = f["rgbd"], f["mask"]
        c = f["camera"] if "camera" in f else None
        camera = _camera(args) if c is None else PinholeCamera(float(c[0]), float(c[1]), float(c[2]), float(c[3]),
                                                               int(c[4]), int(c[5]))
    out = frontend.predict(rgbd, mask, camera)
    save_joints(args.output, out.joints, out.confidence, out.joint_names, clipped=out.clipped)
    print(json.dumps({"frames": int(out.joints.shape[0]), "joints": int(out.joints.shape[1]), "output": str(args.output)}))
    return 0


def _cmd_render(args: argparse.Namespace) -> int:

    from .synthetic import SyntheticRGBD, mann_poses

    pool = mann_poses(_bvh_files(args.data), step=args.frame_step)
    data = SyntheticRGBD(pool, _camera(args))
    frames = data.render(pose_index=np.arange(pool.num_frames), seed=args.seed, progress=not args.no_progress)
    c = data.camera
    out = savez_atomic(
        args.out,
        compressed=True,
        rgbd=frames.rgbd,
        mask=frames.mask,
        joints=frames.joints,
        joint_names=np.array(data.label_names, dtype=str),
        camera=np.array([c.fx, c.fy, c.cx, c.cy, c.width, c.height], dtype=np.float64),
        clip=np.array(pool.clip, dtype=str),
        frame=pool.frame,
    )
    print(json.dumps({"frames": int(pool.num_frames), "output": str(out)}))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_frontend
    from .protocol import ConstantFrontend, HourglassFrontend
    from .synthetic import SyntheticRGBD, mann_poses

    _threads(args)
    frontend = HourglassFrontend.from_checkpoint(args.checkpoint, device=args.device, batch_size=args.batch_size)
    test = SyntheticRGBD(mann_poses(_bvh_files(args.data), step=args.frame_step), _camera(args))
    results: dict[str, Any] = {}
    ev = evaluate_frontend(frontend, test, seed=args.seed, progress=not args.no_progress)
    results["hourglass"] = {"mpjpe_mm": ev.scores.mpjpe_mm, "root_relative_mm": ev.scores.root_relative_mm}
    if args.baseline_data:
        train = SyntheticRGBD(mann_poses(_bvh_files(args.baseline_data), step=args.frame_step), test.camera)
        mean = np.concatenate([train.training_batch(32, seed=[args.seed, 10_000 + i]).target for i in range(8)]).mean(0)
        base = evaluate_frontend(ConstantFrontend(mean, frontend.joint_names), test, seed=args.seed)
        results["constant_mean_pose"] = {"mpjpe_mm": base.scores.mpjpe_mm, "root_relative_mm": base.scores.root_relative_mm}
    results["frames"] = ev.scores.num_frames
    print(json.dumps(results))
    return 0


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--intrinsics", type=float, nargs=6, metavar=("FX", "FY", "CX", "CY", "W", "H"),
                   help="camera intrinsics (default: Kinect v2 depth camera)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_frontend_commands(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``frontend {train, predict, render, evaluate}`` to an argparse subparsers object."""
    front = subparsers.add_parser("frontend", help="keypoint frontend: RGBD + mask -> 3D joints")
    sub = front.add_subparsers(dest="frontend_command", required=True)

    t = sub.add_parser("train", help="train a stacked hourglass on synthetic renders of BVH clips")
    t.add_argument("--data", nargs="+", required=True, help="BVH files or folders (e.g. mann-dog/train)")
    t.add_argument("--out", required=True, help="checkpoint (.safetensors); resumed when it exists")
    t.add_argument("--steps", type=int, default=20000, help="total optimiser steps (a resumed run continues to this)")
    t.add_argument("--batch-size", type=int, default=16, help="images per step")
    t.add_argument("--stacks", type=int, default=2, help="hourglass stacks")
    t.add_argument("--depth", type=int, default=4, help="down-sampling levels per hourglass")
    t.add_argument("--width", type=int, default=256, help="feature channels")
    t.add_argument("--blocks", type=int, default=1, help="residual blocks per level")
    t.add_argument("--optimiser", choices=("rmsprop", "adam"), default="rmsprop", help="optimiser")
    t.add_argument("--lr", type=float, default=2.5e-4, help="learning rate")
    t.add_argument("--heatmap-weight", type=float, default=0.01, help="weight of the heatmap cross-entropy")
    t.add_argument("--frame-step", type=int, default=5, help="use every n-th frame of each clip")
    t.add_argument("--seed", type=int, default=0, help="seed of the data stream and initial weights")
    t.add_argument("--device", default="auto", help="auto (GPU when present), cpu, cuda, ...")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--checkpoint-every", type=int, default=100, help="steps between checkpoints")
    t.add_argument("--validate-every", type=int, default=50, help="steps between validation losses (0: never)")
    t.add_argument("--no-resume", action="store_true", help="start afresh even when --out exists")
    _add_common(t)
    t.set_defaults(frontend_func=_cmd_train)

    p = sub.add_parser("predict", help="3D joints of the RGBD images in an .npz")
    p.add_argument("--checkpoint", required=True, help="trained network (.safetensors from frontend train)")
    p.add_argument("--input", required=True, help=".npz with rgbd (N, H, W, 4), mask (N, H, W)[, camera]")
    p.add_argument("--output", required=True, help=".npz to write (joints, confidence, clipped, joint_names)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    p.add_argument("--batch-size", type=int, default=16, help="images per batch")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    _add_common(p)
    p.set_defaults(frontend_func=_cmd_predict)

    r = sub.add_parser("render", help="render BVH frames from random cameras to an .npz of images and labels")
    r.add_argument("--data", nargs="+", required=True, help="BVH files or folders")
    r.add_argument("--out", required=True, help=".npz to write (rgbd, mask, joints, camera)")
    r.add_argument("--frame-step", type=int, default=20, help="use every n-th frame of each clip")
    r.add_argument("--seed", type=int, default=0, help="seed of the cameras and appearance")
    _add_common(r)
    r.set_defaults(frontend_func=_cmd_render)

    e = sub.add_parser("evaluate", help="MPJPE of a checkpoint on rendered test frames")
    e.add_argument("--checkpoint", required=True, help="trained network (.safetensors from frontend train)")
    e.add_argument("--data", nargs="+", required=True, help="test BVH files or folders")
    e.add_argument("--baseline-data", nargs="+", default=None, help="training clips for the constant mean-pose baseline")
    e.add_argument("--frame-step", type=int, default=20, help="use every n-th frame of each clip")
    e.add_argument("--seed", type=int, default=0, help="seed of the rendered views")
    e.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    e.add_argument("--batch-size", type=int, default=16, help="images per batch")
    e.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    _add_common(e)
    e.set_defaults(frontend_func=_cmd_evaluate)
    return front


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``frontend`` sub-commands; ``argv`` without the leading ``frontend`` (it is accepted too). The
    ``hgplvm`` command line's own handling applies: exit 2 with one line for bad input, 1 for anything
    unexpected, 130 on Ctrl-C."""
    from ..cli import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv)
    return cli_main(["frontend", *(argv[1:] if argv and argv[0] == "frontend" else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
