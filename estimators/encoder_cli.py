"""``hgplvm train-encoder MODEL``: add (or replace) the dog encoder of a trained model file.

A plugin of :mod:`estimators.cli` (registered in its ``PLUGINS``); it imports nothing heavy until run.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_encoder_command"]

#: The per-frame dog encoder's options (dest names): only its training (no --window, --completion, --points) reads them.
_FRAME_OPTIONS = ("every", "hidden", "steps", "tune_steps", "draws", "heads", "fit_targets", "tune_lr", "tune_batch",
                  "online", "tune_every", "mirror", "weight_decay", "residual", "residual_prior", "pose_metric",
                  "clean_fraction", "members", "alternate_metrics", "add_member")
_NETWORK_OPTIONS = ("completion_steps", "completion_draws", "weight_decay")
#: mode -> the mode-specific options (dest names) its training reads; every mode also reads MODEL, --out,
#: --clips, --seed, --threads and --no-progress. An option of another mode given explicitly (not the parser's
#: default) is an error (it used to be ignored silently, e.g. --hidden or --draws with --window).
MODE_OPTIONS: dict[str, tuple[str, ...]] = {
    "frame": _FRAME_OPTIONS,
    "window": ("window_steps", "window_draws", "residual_prior", "pose_metric"),
    "completion": _NETWORK_OPTIONS,
    "points": _NETWORK_OPTIONS,
}
#: the per-frame mode's options read only with a flag on: flag -> those options (--no-online: stage 2 trains on
#: stage 1's pre-drawn samples; --no-residual: no residual head, so no residual prior)
READ_ONLY_WITH = {"online": ("tune_every", "clean_fraction", "mirror"), "residual": ("residual_prior",)}
_MODE_NAMES = {"frame": "the per-frame dog encoder (without --window, --completion or --points)",
               "window": "--window", "completion": "--completion", "points": "--points"}
_CHECKED = tuple(dict.fromkeys(d for names in MODE_OPTIONS.values() for d in names))


def add_encoder_command(subparsers: Any) -> Any:
    """``hgplvm train-encoder MODEL``: add (or replace) the dog encoder of a trained model file."""
    p = subparsers.add_parser(
        "train-encoder", help="add the dog encoder (fast fitting) to a trained model file",
        description="Train the dog encoder (estimators.dog_encoder) of a trained H-GPLVM dog model on its "
                    "training frames (and every --every-th frame of --clips, training clips only) with the "
                    "protocol's simulated noise, and store it in the model file.")
    p.add_argument("model", help="trained model file (.safetensors from `hgplvm train`)")
    p.add_argument("--out", default=None, help="write here (default: replace MODEL, atomically)")
    p.add_argument("--clips", nargs="*", default=[], help="training BVH clips or folders for more poses")
    p.add_argument("--every", type=int, default=10, help="every k-th frame of --clips (default 10)")
    p.add_argument("--hidden", default="512,512,512", help="hidden layer widths (default 512,512,512)")
    p.add_argument("--steps", type=int, default=3000,
                   help="Adam steps on the latents of the model's frames (default 3000)")
    p.add_argument("--tune-steps", type=int, default=16000, help="Adam steps on the decoded pose (default 16000)")
    p.add_argument("--draws", type=int, default=8, help="simulated inputs per training pose")
    p.add_argument("--heads", type=int, default=1,
                   help="latent hypotheses per frame, trained min-over-K; the fit keeps the best (default 1)")
    p.add_argument("--fit-targets", action=argparse.BooleanOptionalAction, default=True,
                   help="stage 1 also regresses the multi-start fit's latents of the --clips poses (default on)")
    p.add_argument("--tune-lr", type=float, default=1e-3, help="learning rate on the decoded pose (default 1e-3)")
    p.add_argument("--tune-batch", type=int, default=128, help="batch size on the decoded pose (default 128)")
    p.add_argument("--online", action=argparse.BooleanOptionalAction, default=True,
                   help="the decoded-pose stage simulates every batch afresh from its pose pool (default on; "
                        "--no-online: the pre-drawn samples of the first stage)")
    p.add_argument("--tune-every", type=int, default=1,
                   help="with --online: the decoded-pose stage's pool, every k-th frame of --clips (default 1)")
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=False,
                   help="with --online: half of the decoded-pose stage's poses mirrored left-right")
    p.add_argument("--weight-decay", type=float, default=None,
                   help="AdamW weight decay (the encoder's decoded-pose stage, default 0; with --completion / --points "
                        "their training, default CompletionOptions' / POINTS_OPTIONS')")
    p.add_argument("--residual", action=argparse.BooleanOptionalAction, default=True,
                   help="also predict the decoder's feature residual (the pose off the GP means' manifold; "
                        "default on)")
    p.add_argument("--residual-prior", type=float, default=None,
                   help="with --residual: weight of the fit's residual prior in stage 2 (1: the fit's balance; "
                        "default 0: the best encoder alone on validation; 0.3: a better start for --refine; "
                        "with --window default 0.3)")
    p.add_argument("--pose-metric", choices=("squared", "distance"), default="squared",
                   help="stage 2's per-point error: the mean squared joint error (default) or the mean joint "
                        "distance (the MPJPE)")
    p.add_argument("--clean-fraction", type=float, default=0.5,
                   help="with --online: the fraction of the decoded-pose stage's samples without measurement noise "
                        "and outliers (exact points where seen; default 0.5)")
    p.add_argument("--window", action="store_true",
                   help="train the window encoder (estimators.window_encoder: the frames around each one, for "
                        "whole clips) from the model's per-frame encoder instead; needs --clips")
    p.add_argument("--window-steps", type=int, default=8000, help="with --window: Adam steps (default 8000)")
    p.add_argument("--window-draws", type=int, default=8,
                   help="with --window: simulated passes over every clip (default 8)")
    p.add_argument("--completion", action="store_true",
                   help="train the completion network (estimators.completion: every point of a frame from the "
                        "frames around it, the whole-clip fit's pseudo-observations of hidden points) instead; "
                        "needs --clips")
    p.add_argument("--points", action="store_true",
                   help="train the points network (the completion network with weight decay 1.0: the seen points of a frame "
                        "from the frames around it, the targets of the fit option point_refine) instead; needs --clips")
    p.add_argument("--completion-steps", type=int, default=None,
                   help="with --completion or --points: Adam steps (default 20000)")
    p.add_argument("--completion-draws", type=int, default=None,
                   help="with --completion or --points: simulated passes over every clip (default 8)")
    p.add_argument("--members", type=int, default=None,
                   help="networks of the dog encoder's ensemble, trained from seeds --seed, --seed + 1, ..., "
                        "alternating the decoded-pose metric (squared, distance, ...); the fit averages their "
                        "decoded features (default 2; 1 with --add-member)")
    p.add_argument("--alternate-metrics", action=argparse.BooleanOptionalAction, default=True,
                   help="the members alternate --pose-metric between squared and distance (default on)")
    p.add_argument("--add-member", action="store_true",
                   help="add the new network to the model's existing dog encoder as one more member of its "
                        "ensemble (give another --seed); the fit averages the members' decoded features")
    p.add_argument("--seed", type=int, default=0, help="random seed (simulation, initialisation)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
    p.set_defaults(func=_cmd_train_encoder, option_defaults={d: p.get_default(d) for d in _CHECKED})
    return p


def _given(args: Any, names: tuple[str, ...]) -> list[str]:
    """The options of ``names`` (dest names) given other than the parser's default, as written."""
    defaults = getattr(args, "option_defaults", {})
    out = []
    for d in names:
        if d in defaults and getattr(args, d, None) != defaults[d]:
            flag = d.replace("_", "-")
            out.append(f"--no-{flag}" if getattr(args, d) is False and defaults[d] is True else f"--{flag}")
    return out


def _check_mode_options(args: Any) -> None:
    """A clear error, before any work, for an option the chosen mode's training does not read (MODE_OPTIONS,
    READ_ONLY_WITH)."""
    modes = [m for m in ("window", "completion", "points") if getattr(args, m)]
    if len(modes) > 1:
        raise ValueError("--window, --completion and --points: train one at a time")
    if (args.add_member or args.members is not None) and modes:
        raise ValueError("--add-member and --members train per-frame dog encoders, not a --window, --completion or "
                         "--points network")
    mode = modes[0] if modes else "frame"
    unread = _given(args, tuple(d for d in _CHECKED if d not in MODE_OPTIONS[mode]))
    if unread:
        raise ValueError(f"{', '.join(unread)}: not read by {_MODE_NAMES[mode]} (see hgplvm train-encoder --help)")
    for flag, names in READ_ONLY_WITH.items():
        unread = _given(args, names) if mode == "frame" and not getattr(args, flag) else []
        if unread:
            raise ValueError(f"{', '.join(unread)}: not read with --no-{flag} (see hgplvm train-encoder --help)")


def _cmd_train_encoder(args: Any) -> int:
    _check_mode_options(args)  # before loading anything
    import torch

    from .dog import DogModel, read_motions
    from .dog_encoder import DEFAULT_MEMBERS, train_encoder_into

    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        raise ValueError(f"--hidden must be integers a,b,..., got {args.hidden!r}") from None
    dm = DogModel.load(args.model)
    motions = read_motions(args.clips, progress=args.progress) if args.clips else []
    if args.completion or args.points:
        return _train_points_network(dm, motions, args)
    if args.window:
        from .window_encoder import train_window_encoder

        if not motions:
            raise ValueError("--window needs training clips (--clips)")
        _, rec = train_window_encoder(dm, motions, steps=args.window_steps, draws=args.window_draws,
                                      residual_prior=0.3 if args.residual_prior is None else args.residual_prior,
                                      pose_metric=args.pose_metric,
                                      seed=args.seed, progress=args.progress)
        dm.info["window_encoder"] = {k: rec[k] for k in ("seconds", "frames", "draws", "steps", "offsets", "fps",
                                                         "residual_prior", "pose_metric", "clips")}
        out = args.out or args.model
        dm.save(out)
        print(f"trained the window encoder in {rec['seconds']:.1f} s ({rec['frames']} simulated frames, "
              f"{args.window_steps} steps); saved {out}")
        return 0
    rec = train_encoder_into(dm, motions, every=args.every, progress=args.progress, hidden=hidden,
                             steps=args.steps, tune_steps=args.tune_steps, draws=args.draws, seed=args.seed,
                             heads=args.heads, fit_targets=args.fit_targets, tune_lr=args.tune_lr,
                             tune_batch=args.tune_batch, online=args.online, tune_every=args.tune_every,
                             mirror=args.mirror, weight_decay=args.weight_decay or 0.0, residual=args.residual,
                             residual_prior=0.0 if args.residual_prior is None else args.residual_prior,
                             pose_metric=args.pose_metric, clean_fraction=args.clean_fraction,
                             add_member=args.add_member,
                             members=args.members if args.members is not None else (1 if args.add_member else
                                                                                    DEFAULT_MEMBERS),
                             alternate=args.alternate_metrics)
    out = args.out or args.model
    dm.save(out)
    if args.add_member or rec["member"] > 0:
        print(f"the dog encoder's ensemble has {rec['member'] + 1} networks")
    print(f"trained the dog encoder in {rec['seconds']:.1f} s ({rec['samples']} samples, hidden {list(hidden)}, "
          f"{args.steps} + {args.tune_steps} steps, {args.heads} head(s)); saved {out}")
    return 0


def _train_points_network(dm: Any, motions: list[Any], args: Any) -> int:
    """``--completion`` / ``--points``: train that network, record it in the file's info and save."""
    from .completion import POINTS_OPTIONS, CompletionOptions, train_completion, train_points

    what = "points" if args.points else "completion"
    if not motions:
        raise ValueError(f"--{what} needs training clips (--clips)")
    base = POINTS_OPTIONS if args.points else CompletionOptions()
    steps = base.steps if args.completion_steps is None else args.completion_steps
    draws = base.draws if args.completion_draws is None else args.completion_draws
    train = train_points if args.points else train_completion
    wd = base.weight_decay if args.weight_decay is None else args.weight_decay
    _, rec = train(dm, motions, steps=steps, draws=draws, seed=args.seed, weight_decay=wd, progress=args.progress)
    dm.info[what] = {k: rec[k] for k in ("seconds", "frames", "draws", "steps", "offsets", "fps", "clips", "hidden",
                                         "train_mpjpe_mm")}
    out = args.out or args.model
    dm.save(out)
    print(f"trained the {what} network in {rec['seconds']:.1f} s ({rec['frames']} simulated frames, {steps} steps, "
          f"training MPJPE {rec['train_mpjpe_mm']:.1f} mm); saved {out}")
    return 0
