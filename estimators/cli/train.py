"""``hgplvm train``: train a motion prior on BVH clips or the procedural gaits."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from typing import Any

from ._args import (
    CLIError,
    add_command,
    add_common,
    check_output,
    float_at_least,
    int_at_least,
    json_object,
    latent_dims_arg,
    set_threads,
    tree_arg,
)

#: options read only in some ways of training (dest names), checked against the parser's defaults
CONDITIONAL = ("latent_dims", "frames", "gaits", "gait_seconds", "lengthscale_floor", "dynamics",
               "model_error_frames", "model_error_iters", "model_error_every")


def check_training_options(args: argparse.Namespace) -> None:
    """A clear error for an option this way of training does not read (they used to be ignored): the
    procedural gaits' options with BVH clips, ``--frames`` with ``--every`` (without ``--run``),
    ``--latent-dims`` with a JSON tree (its spec gives every q), the model error's fold options with
    ``--model-error-folds 0``, and a flag that ``--options`` overrides."""
    d = getattr(args, "train_defaults", {})

    def given(name: str) -> bool:
        return name in d and getattr(args, name, d[name]) != d[name]

    unused = []
    if getattr(args, "data", None):
        unused += [f for f, n in (("--gaits", "gaits"), ("--gait-seconds", "gait_seconds")) if given(n)]
    if getattr(args, "every", None) is not None and getattr(args, "run", None) is None and given("frames"):
        unused.append("--frames (with --every: every k-th frame of each clip, however many)")
    if isinstance(getattr(args, "tree", None), dict) and given("latent_dims"):
        unused.append("--latent-dims (a JSON tree gives each node's latent_dim)")
    if getattr(args, "model_error_folds", None) == 0:
        unused += [f"--model-error-{n.split('_')[-1]}" for n in ("model_error_frames", "model_error_iters",
                                                                 "model_error_every") if given(n)]
    if unused:
        raise CLIError(f"{'; '.join(unused)}: not read in this way of training")
    opts = getattr(args, "options", None) or {}
    clash = [f"--{n.replace('_', '-')}" for n in ("lengthscale_floor", "dynamics")
             if n in opts and (given(n) if n == "lengthscale_floor" else getattr(args, n, None) is not None)]
    if clash:
        raise CLIError(f"{', '.join(clash)}: given twice, as a flag and in --options; give one")


def _training_motions(args: argparse.Namespace) -> list[Any]:
    from ..dog import procedural_motions, read_motions

    if args.data:
        return read_motions(args.data, progress=args.progress)
    return procedural_motions(args.gaits, duration=args.gait_seconds, seed=args.seed, progress=args.progress)


#: Objective evaluations per L-BFGS iteration (strong Wolfe line search), for the time estimate of
#: ``hgplvm train``; measured on the dog tree (bench/RESULTS.md, "CLI and demo").
EVALS_PER_ITERATION = 1.35


def format_seconds(s: float) -> str:
    return f"{s:.0f} s" if s < 90 else f"{s / 60:.0f} min" if s < 5400 else f"{s / 3600:.1f} h"


def _time_estimate(iters: int) -> Callable[[Any], None]:
    """An ``on_start`` hook: time one objective + gradient of the built model and print the estimate."""

    def hook(model: Any) -> None:
        times = []
        for _ in range(2):  # the first call pays one-off costs; the second is the steady state
            t = time.perf_counter()
            (-model.log_joint() / model.num_frames).backward()
            times.append(time.perf_counter() - t)
        for p in model.parameters():
            p.grad = None
        est = times[-1] * iters * EVALS_PER_ITERATION
        print(f"one objective and gradient take {times[-1]:.2f} s on {model.num_frames} frames: {iters} "
              f"L-BFGS iterations take about {format_seconds(est)} (less if it converges; Ctrl-C stops "
              "early and saves the best state so far)", flush=True)

    return hook


#: What ``hgplvm train`` prints before training when it will also train the dog encoder.
ENCODER_NOTE = ("after the tree: the dog encoder (2 networks; about 30 min of one core on the 34 training clips, "
                "bench/RESULTS.md; --no-encoder skips it, `hgplvm train-encoder` adds it later)")


def default_encoder(args: argparse.Namespace) -> bool:
    """Whether ``hgplvm train`` trains the dog encoder: ``--encoder`` / ``--no-encoder`` when given, else
    the recipe of the dog tree on motion capture (issue #18: the tree with the encoder is the best per-frame
    fit on the validation split of the training clips), i.e. on for ``--tree dog`` (and ``--tree flat``, so
    that a flat baseline is trained the same way) with BVH clips, off for a JSON tree spec and for the
    procedural gaits (the quick toy path)."""
    if args.encoder is not None:
        return bool(args.encoder)
    return args.tree in ("dog", "flat") and bool(args.data)


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "--out", inputs=args.data)
    check_training_options(args)
    from ..dog import train_dog_model

    tree: Any = args.tree
    if isinstance(tree, dict):
        from hgplvm import TreeSpec

        try:
            TreeSpec.from_dict(tree)
        except ValueError as e:
            raise CLIError(f"--tree: {e}") from None
        except (TypeError, KeyError, IndexError, AttributeError, RecursionError) as e:
            raise CLIError(f"--tree: not a valid tree spec ({type(e).__name__}: {e})") from None
    options = dict(args.options or {})
    from hgplvm.model import DEFAULT_OPTIONS

    unknown = sorted(set(options) - set(DEFAULT_OPTIONS))
    if unknown:
        raise CLIError(f"--options: unknown model option(s) {unknown}; known: {sorted(DEFAULT_OPTIONS)}")
    if args.lengthscale_floor:
        options.setdefault("lengthscale_floor", args.lengthscale_floor)
    set_threads(args.threads)
    motions = _training_motions(args)
    if args.dynamics:
        from ..sequence_cli import dynamics_arg

        options = dict(options or {})
        options.setdefault("dynamics", dynamics_arg(args.dynamics))
    from ..sample_cli import check_model_error_options

    check_model_error_options(args, motions)
    encoder = default_encoder(args)
    if encoder:
        print(ENCODER_NOTE, flush=True)
    t0 = time.perf_counter()
    dm = train_dog_model(motions, tree=tree, latent_dims=args.latent_dims, num_frames=args.frames,
                         every=args.every, run=args.run, max_iter=args.iters, model_options=options, seed=args.seed,
                         checkpoint=args.out if args.checkpoint_every else None,
                         checkpoint_every=args.checkpoint_every or 25, progress=args.progress,
                         on_start=_time_estimate(args.iters), keep_on_interrupt=True)
    dm.info["source"] = [str(p) for p in args.data] if args.data else f"procedural gaits ({args.gaits} clips)"
    if encoder and dm.info["status"] != "interrupted":  # the dog encoder, from the same clips
        from ..dog_encoder import train_encoder_into

        t1 = time.perf_counter()
        try:
            train_encoder_into(dm, motions, progress=args.progress)
        except KeyboardInterrupt:  # the trained tree (and any finished network) is kept
            dm.save(args.out)
            enc = dm.info.get("encoder")
            done = 0 if enc is None else 1 + len(enc.get("members", []))
            print(f"hgplvm train: interrupted while training the dog encoder; saved the trained tree with {done} "
                  f"finished encoder network(s) to {args.out} (`hgplvm train-encoder` trains it later)",
                  file=sys.stderr)
            return 130
        print(f"trained the dog encoder in {format_seconds(time.perf_counter() - t1)}", flush=True)
    dm.save(args.out)
    if dm.info["status"] == "interrupted":
        print(f"hgplvm train: interrupted after {dm.info['iterations']} iterations; saved the best state so far "
              f"to {args.out}", file=sys.stderr)
        return 130
    print(dm.prior.summary() if hasattr(dm.prior, "summary") else dm.kind)
    print(f"trained on {dm.info['num_frames']} frames in {time.perf_counter() - t0:.1f} s "
          f"({dm.info['iterations']} iterations, {dm.info['status']}); saved {args.out}")
    if args.model_error_folds:
        from ..sample_cli import train_and_store_model_error

        return train_and_store_model_error(args, dm, motions, tree=tree, options=options)
    return 0


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``hgplvm train`` to the subparsers ``sub``."""
    t = add_command(sub, "train", "train a motion prior on BVH clips or the procedural gaits",
                    epilog="Training time grows with the cube of --frames: the defaults (2000 frames, 105 iterations) "
                           "take about 15 minutes on one core, and the dog encoder that follows on BVH clips about 30 "
                           "more; an estimate is printed before training starts. Ctrl-C saves the best state so far "
                           "to --out.")
    t.add_argument("data", nargs="*", help="BVH files or folders (none: the built-in procedural gaits)")
    t.add_argument("--out", required=True, help="model file to write (.safetensors)")
    t.add_argument("--tree", type=tree_arg, default="dog",
                   help="'dog' (9 nodes), 'flat' (one node) or a JSON tree spec (file or text)")
    t.add_argument("--latent-dims", type=latent_dims_arg, default=3, help="q of every node, or name=q,...")
    t.add_argument("--iters", type=int_at_least(0), default=105,
                   help="L-BFGS iterations (105: the dog models of every figure in bench/RESULTS.md)")
    t.add_argument("--frames", type=int_at_least(1), default=2000, help="training frames spread evenly over the clips")
    t.add_argument("--every", type=int_at_least(1), default=None,
                   help="instead of --frames: every k-th frame of each clip")
    t.add_argument("--run", type=int_at_least(2), default=None,
                   help="--frames as runs of k consecutive frames (--every source frames apart), spread over "
                   "the clips: training sequences for --dynamics")
    t.add_argument("--dynamics", default=None, help="GP dynamics on latents: 'root', node names (a,b,...), "
                   "or JSON {'nodes': [...], 'order': 1|2, 'weight': w} (hgplvm.dynamics)")
    t.add_argument("--gaits", type=int_at_least(1, 1000), default=12, help="procedural clips when no data is given")
    t.add_argument("--gait-seconds", type=float_at_least(0.1, hi=600.0), default=2.0,
                   help="length of each procedural clip (s)")
    t.add_argument("--lengthscale-floor", type=float_at_least(0.0, hi=100.0), default=0.3,
                   help="lower bound of every lengthscale (chosen on held-out training clips; 0 for none)")
    t.add_argument("--options", type=json_object, default=None,
                   help="HGPLVM options as a JSON object (text or file), e.g. '{\"noise_floor\": 1e-5}'")
    t.add_argument("--checkpoint-every", type=int_at_least(0), default=0,
                   help="save to --out every k iterations (0: only at the end)")
    t.add_argument("--seed", type=int, default=0, help="random seed (initialisation, procedural gaits)")
    t.add_argument("--encoder", action=argparse.BooleanOptionalAction, default=None,
                   help="also train the dog encoder (the fast, default fit: 2 networks, about 30 min of one core on "
                        "the 34 training clips; see `hgplvm train-encoder`). Default: on for --tree dog or flat "
                        "with BVH clips, off otherwise (a JSON tree, the procedural gaits)")
    from ..sample_cli import add_model_error_training_options

    add_model_error_training_options(t, int_at_least)
    add_common(t)
    t.set_defaults(func=run, train_defaults={n: t.get_default(n) for n in CONDITIONAL})
    return t
