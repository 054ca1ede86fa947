"""``hgplvm evaluate``: the evaluation protocol (docs/evaluation.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ._args import (
    CLIError,
    add_command,
    add_common,
    check_output,
    checked_fit_options,
    dataclass_kwargs,
    int_at_least,
    int_list,
    json_object,
    name_list,
    noise_arg,
    set_threads,
)

#: options of one protocol only (dest names); set with the other they would be ignored, so they are an error
FRAMES_ONLY = ("every", "flat_total_model", "baseline_dir", "baseline_iter", "pca_dim", "nn_data", "nn_every",
               "scheduler", "workers", "retries")
SEQUENCE_ONLY = ("window_seconds", "windows_per_clip", "dropout_fraction", "smoothness", "per_frame_model",
                 "sequence_options")


def _check_protocol_options(args: argparse.Namespace) -> None:
    """A clear error for an option the chosen ``--protocol`` does not read (it used to be ignored silently,
    e.g. ``--scheduler local`` or ``--noise '{...}'`` with ``--protocol sequence``)."""
    protocol = getattr(args, "protocol", "frames")
    defaults = getattr(args, "option_defaults", {})
    unused = FRAMES_ONLY if protocol == "sequence" else SEQUENCE_ONLY
    given = ["--" + d.replace("_", "-") for d in unused if d in defaults and getattr(args, d, None) != defaults[d]]
    if given:
        raise CLIError(f"{', '.join(given)}: not used by --protocol {protocol} (see hgplvm evaluate --help)")
    if protocol != "sequence" and not getattr(args, "scheduler", None):
        stray = [f"--{d}" for d in ("workers", "retries") if d in defaults and getattr(args, d) != defaults[d]]
        if stray:
            raise CLIError(f"{', '.join(stray)}: options of --scheduler (one task per clip and seed); without it the "
                           "protocol runs in this process")
    if protocol == "sequence":
        from ..simulate import NOISE_PRESETS

        if not isinstance(args.noise, str) or args.noise not in NOISE_PRESETS:
            raise CLIError(f"--noise: --protocol sequence takes a setting name ({', '.join(NOISE_PRESETS)}), got "
                           f"{args.noise!r} (NoiseModel fields as JSON are for --protocol frames)")


def option_defaults(e: argparse.ArgumentParser) -> dict[str, Any]:
    """The parser's defaults of the protocol-specific options (kept on the parsed arguments for the check)."""
    return {d: e.get_default(d) for d in FRAMES_ONLY + SEQUENCE_ONLY}


def run(args: argparse.Namespace) -> int:
    check_output(args.json, "--json", inputs=[args.model, args.clips])
    _check_protocol_options(args)
    if getattr(args, "protocol", "frames") == "sequence":
        from ..evaluate_sequence import run_cli

        return run_cli(args)

    from ..baselines import pose_library
    from ..dog import DogModel, read_motions
    from ..evaluate import METHODS, default_methods, evaluate, format_table, write_json
    from ..simulate import NOISE_PRESETS, NoiseModel

    bad = [m for m in args.methods if m not in METHODS]
    if bad:
        raise CLIError(f"--methods: unknown method(s) {bad}; known: {', '.join(METHODS)}")
    noise: Any = args.noise
    if isinstance(noise, str):
        if noise not in NOISE_PRESETS:
            raise CLIError(f"--noise: unknown setting {noise!r}; known: {', '.join(NOISE_PRESETS)} (or NoiseModel "
                           "fields as JSON)")
    else:
        noise = NoiseModel(**dataclass_kwargs(NoiseModel, noise, "--noise"))
    fit_options = checked_fit_options(args.fit_options or {}, "--fit-options")
    if not Path(args.clips).is_dir():
        raise CLIError(f"--clips {args.clips}: not a folder")
    set_threads(args.threads)
    model = DogModel.load(args.model)
    nn_lib = None
    if args.nn_data:
        nn_lib = pose_library(model, read_motions(args.nn_data, progress=args.progress), every=args.nn_every)
    meths = default_methods(
        model, args.methods, flat=DogModel.load(args.flat_model) if args.flat_model else None,
        flat_total=DogModel.load(args.flat_total_model) if args.flat_total_model else None,
        pca_dim=args.pca_dim, nn_library=nn_lib, fit_options=fit_options,
        baseline_iter=args.baseline_iter, baseline_dir=args.baseline_dir, progress=args.progress,
    )
    if args.scheduler:  # one task per clip and seed (estimators.batch)
        from ..batch import evaluate_many

        res = evaluate_many(meths, args.clips, scheduler=args.scheduler, workers=args.workers, every=args.every,
                            seeds=args.seeds, noise=noise, retries=args.retries, threads=args.threads or 1,
                            progress=args.progress)
    else:
        res = evaluate(meths, args.clips, every=args.every, seeds=args.seeds, noise=noise,
                       progress=args.progress)
    res["command"] = "hgplvm " + " ".join(sys.argv[1:]) if args.record_command else None
    print(format_table(res))
    if args.json:
        write_json(res, args.json)
        print(f"wrote {args.json}")
    return 0


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``hgplvm evaluate`` to the subparsers ``sub``."""
    from ..sequence_cli import add_evaluate_arguments

    e = add_command(sub, "evaluate", "the evaluation protocol (simulated network output on test clips)",
                    epilog="The protocol is described in docs/evaluation.md.")
    e.add_argument("--model", required=True, help="trained model file (.safetensors)")
    e.add_argument("--clips", required=True, help="folder of test BVH clips")
    e.add_argument("--every", type=int_at_least(1), default=20, help="test on every k-th frame of each clip")
    e.add_argument("--seeds", type=int_list, default=[0, 1, 2], help="noise seeds, comma-separated")
    e.add_argument("--methods", type=name_list, default=["raw", "hgplvm", "hgplvm_root", "flat", "flat_total",
                                                          "pca", "nn"],
                   help="methods, comma-separated (also: encoder, encoder_refine for a model with a dog encoder)")
    e.add_argument("--noise", type=noise_arg, default="default", help="setting name (default, clean, heavy_tails, "
                   "two_limbs, tail_and_head) or NoiseModel fields as JSON; the protocol's setting is 'default'")
    e.add_argument("--json", default=None, help="write the results here")
    e.add_argument("--flat-model", default=None, help="trained flat GPLVM with the root's latent dimension")
    e.add_argument("--flat-total-model", default=None, help="trained flat GPLVM with the tree's total dimension")
    e.add_argument("--baseline-dir", default=None, help="cache for flat models trained here")
    e.add_argument("--baseline-iter", type=int_at_least(0), default=300,
                   help="L-BFGS iterations of flat models trained here")
    e.add_argument("--pca-dim", type=int_at_least(1), default=None, help="PCA components (default: the tree's total q)")
    e.add_argument("--nn-data", default=None, help="BVH folder for the nearest-neighbour poses (default: the "
                   "model's training frames)")
    e.add_argument("--nn-every", type=int_at_least(1), default=5, help="every k-th frame of --nn-data")
    e.add_argument("--fit-options", type=json_object, default=None,
                   help="FitOptions fields as a JSON object, for every fitted method")
    add_evaluate_arguments(e)
    e.add_argument("--no-record-command", dest="record_command", action="store_false",
                   help="leave the command line out of the JSON")
    add_common(e)
    e.set_defaults(func=run)
    return e
