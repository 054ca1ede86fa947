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
from ..cli._args import CLIError, float_at_least, int_at_least, set_threads, threads_arg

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
        return PinholeCamera(*args.intrinsics)
    return PinholeCamera()


def _threads(args: argparse.Namespace) -> None:
    set_threads(getattr(args, "threads", None))


#: The architecture options of ``frontend train``: option -> (HourglassConfig field, default).
_ARCH = {"stacks": ("num_stacks", 2), "depth": ("depth", 4), "width": ("width", 256), "blocks": ("num_blocks", 1)}
_OPTIMISERS = {"RMSprop": "rmsprop", "Adam": "adam"}
_DEFAULT_OPTIMISER, _DEFAULT_LR = "rmsprop", 2.5e-4


def _train_settings(args: argparse.Namespace) -> tuple[dict[str, int], str, float]:
    """Architecture (HourglassConfig fields), optimiser and learning rate of ``frontend train``: the options
    given; for those left out, the checkpoint's when resuming, else the defaults. The checkpoint fixes the
    architecture and the optimiser: a given value that differs from its own is an error naming both."""
    arch = dict(_ARCH.values())
    optimiser, lr = _DEFAULT_OPTIMISER, _DEFAULT_LR
    out = Path(args.out)
    if not args.no_resume and out.is_file():
        from .checkpoint import read_settings

        config, opt = read_settings(out)
        arch = {f: int(config.get(f, default)) for f, default in _ARCH.values()}
        stored = {f"--{o}": arch[f] for o, (f, _) in _ARCH.items()}
        if opt is not None:
            optimiser, lr = _OPTIMISERS.get(opt["type"], opt["type"]), float(opt["param_groups"][0]["lr"])
            stored["--optimiser"] = optimiser
        for option, value in stored.items():
            given = getattr(args, option[2:])
            if given is not None and given != value:
                raise CLIError(f"{option} {given}: the checkpoint {out} being resumed has {option} {value}, and it "
                               f"fixes the architecture and optimiser (leave {option} out, or start afresh with "
                               "--no-resume or another --out)")
    arch.update({f: getattr(args, o) for o, (f, _) in _ARCH.items() if getattr(args, o) is not None})
    return arch, args.optimiser or optimiser, lr if args.lr is None else args.lr


def _cmd_train(args: argparse.Namespace) -> int:
    from .hourglass import HourglassConfig
    from .synthetic import SyntheticRGBD, mann_poses
    from .train import FrontendTrainer, TrainConfig

    arch, optimiser, lr = _train_settings(args)
    _threads(args)
    pool = mann_poses(_bvh_files(args.data), step=args.frame_step, progress=not args.no_progress)
    data = SyntheticRGBD(pool, _camera(args))
    config = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        optimiser=optimiser,
        lr=lr,
        heatmap_weight=args.heatmap_weight,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        validate_every=args.validate_every,
    )
    network = HourglassConfig(num_stacks=arch["num_stacks"], depth=arch["depth"], width=arch["width"],
                              num_blocks=arch["num_blocks"])
    validation = data.training_batch(args.batch_size, seed=[args.seed, 0]) if args.validate_every else None
    trainer = FrontendTrainer(
        data, config, network=network, checkpoint=args.out, resume=not args.no_resume, device=args.device,
        validation=validation,
    )
    print(
        f"frontend train: {pool.num_frames} poses, {trainer.model.num_parameters():,} parameters, "
        f"device {trainer.device}, {optimiser} lr {lr:g}, from step {trainer.step} to {config.steps}",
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
    if c is not None and np.shape(c) != (6,):
        raise ValueError(f"frontend predict: {args.input}'s camera array must hold fx, fy, cx, cy, width, height; "
                         f"it has shape {np.shape(c)}")
    if args.intrinsics or c is None:  # given, --intrinsics overrides the input's camera
        camera = _camera(args)
        if c is not None and not np.array_equal(np.asarray(c, dtype=np.float64), args.intrinsics):
            print(f"frontend predict: note: --intrinsics {' '.join(f'{v:g}' for v in args.intrinsics)} overrides the "
                  f"camera of {args.input} ({' '.join(f'{float(v):g}' for v in c)})", file=sys.stderr)
    else:
        camera = PinholeCamera(float(c[0]), float(c[1]), float(c[2]), float(c[3]), int(c[4]), int(c[5]))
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


_KINECT = "the Kinect v2 depth camera"
_BATCH = {"type": int_at_least(1), "default": 16, "help": "images per batch"}
_THREADS = {"type": threads_arg, "default": None, "help": "torch CPU threads (default: torch's choice)"}


def _add_common(p: argparse.ArgumentParser, intrinsics: str = f"camera intrinsics (default: {_KINECT})") -> None:
    p.add_argument("--intrinsics", type=float, nargs=6, metavar=("FX", "FY", "CX", "CY", "W", "H"), help=intrinsics)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_train(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("train", help="train a stacked hourglass on synthetic renders of BVH clips")
    t.add_argument("--data", nargs="+", required=True, help="BVH files or folders (e.g. mann-dog/train)")
    t.add_argument("--out", required=True, help="checkpoint (.safetensors); resumed when it exists")
    t.add_argument("--steps", type=int_at_least(1), default=20000,
                   help="total optimiser steps (a resumed run continues to this)")
    t.add_argument("--batch-size", type=int_at_least(1), default=16, help="images per step")
    kept = "; a resumed run keeps the checkpoint's, and a different value is an error"
    for option, text in (("stacks", "hourglass stacks"), ("depth", "down-sampling levels per hourglass"),
                         ("width", "feature channels"), ("blocks", "residual blocks per level")):
        t.add_argument(f"--{option}", type=int_at_least(1), default=None,
                       help=f"{text} (default: {_ARCH[option][1]}{kept})")
    t.add_argument("--optimiser", choices=("rmsprop", "adam"), default=None,
                   help=f"optimiser (default: {_DEFAULT_OPTIMISER}{kept})")
    t.add_argument("--lr", type=float_at_least(0, open_=True), default=None,
                   help=f"learning rate (default: {_DEFAULT_LR:g}; a resumed run keeps the checkpoint's unless "
                        "--lr is given, which then replaces it)")
    t.add_argument("--heatmap-weight", type=float_at_least(0), default=0.01,
                   help="weight (>= 0) of the heatmap cross-entropy")
    t.add_argument("--frame-step", type=int_at_least(1), default=5, help="use every n-th frame of each clip")
    t.add_argument("--seed", type=int, default=0, help="seed of the data stream and initial weights")
    t.add_argument("--device", default="auto", help="auto (GPU when present), cpu, cuda, ...")
    t.add_argument("--threads", **_THREADS)
    t.add_argument("--checkpoint-every", type=int_at_least(1), default=100, help="steps between checkpoints")
    t.add_argument("--validate-every", type=int_at_least(0), default=50,
                   help="steps between validation losses (0: never)")
    t.add_argument("--no-resume", action="store_true", help="start afresh even when --out exists")
    _add_common(t)
    t.set_defaults(frontend_func=_cmd_train)


def add_frontend_commands(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``frontend {train, predict, render, evaluate}`` to an argparse subparsers object."""
    front = subparsers.add_parser("frontend", help="keypoint frontend: RGBD + mask -> 3D joints")
    sub = front.add_subparsers(dest="frontend_command", required=True)
    _add_train(sub)

    p = sub.add_parser("predict", help="3D joints of the RGBD images in an .npz")
    p.add_argument("--checkpoint", required=True, help="trained network (.safetensors from frontend train)")
    p.add_argument("--input", required=True, help=".npz with rgbd (N, H, W, 4), mask (N, H, W)[, camera]")
    p.add_argument("--output", required=True, help=".npz to write (joints, confidence, clipped, joint_names)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    p.add_argument("--batch-size", **_BATCH)
    p.add_argument("--threads", **_THREADS)
    _add_common(p, "camera intrinsics of the images; given, they override the input's camera array "
                   f"(default: the input's camera array, else {_KINECT})")
    p.set_defaults(frontend_func=_cmd_predict)

    r = sub.add_parser("render", help="render BVH frames from random cameras to an .npz of images and labels")
    r.add_argument("--data", nargs="+", required=True, help="BVH files or folders")
    r.add_argument("--out", required=True, help=".npz to write (rgbd, mask, joints, camera)")
    r.add_argument("--frame-step", type=int_at_least(1), default=20, help="use every n-th frame of each clip")
    r.add_argument("--seed", type=int, default=0, help="seed of the cameras and appearance")
    _add_common(r, f"camera intrinsics of the renders, written to the .npz as its camera array (default: {_KINECT})")
    r.set_defaults(frontend_func=_cmd_render)

    e = sub.add_parser("evaluate", help="MPJPE of a checkpoint on rendered test frames")
    e.add_argument("--checkpoint", required=True, help="trained network (.safetensors from frontend train)")
    e.add_argument("--data", nargs="+", required=True, help="test BVH files or folders")
    e.add_argument("--baseline-data", nargs="+", default=None, help="training clips for the constant mean-pose baseline")
    e.add_argument("--frame-step", type=int_at_least(1), default=20, help="use every n-th frame of each clip")
    e.add_argument("--seed", type=int, default=0, help="seed of the rendered views")
    e.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    e.add_argument("--batch-size", **_BATCH)
    e.add_argument("--threads", **_THREADS)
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
