"""``hgplvm fit``: fit a model to 3D joints, one clip or many (:mod:`estimators.batch`)."""

from __future__ import annotations

import argparse
from typing import Any

from ._args import (
    CLIError,
    add_command,
    add_common,
    check_output,
    checked_fit_options,
    float_at_least,
    int_at_least,
    json_object,
    set_threads,
    up_axis_arg,
)


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "--out", inputs=[p for p in (args.model, args.joints) if p])
    check_output(args.bvh, "--bvh", inputs=[p for p in (args.model, args.joints, args.out) if p])
    from ..dog import DogModel
    from ..fitting import fit_to_joints
    from ..joints_file import model_points, read_joints

    many = bool(args.inputs or args.out_dir or args.scheduler)
    stray = [f for f, given in (("--workers", args.workers is not None), ("--retries", args.retries != 1),
                                ("--no-resume", not args.resume)) if given and not many]
    if stray:
        raise CLIError(f"{', '.join(stray)}: options of many clips (INPUT... --out-dir DIR), not of one clip's fit")
    opts = _fast(args, _footage(args, checked_fit_options(args.options or {}, "--options")))
    for k in ("free", "rotation", "loss", "up"):
        if getattr(args, k) is not None:
            opts[k] = getattr(args, k)
    if args.sequence:
        opts["sequence"] = True
    if args.smoothness:
        opts["smoothness"] = args.smoothness
        opts["sequence"] = True
    if args.estimate_shape:
        opts["estimate_shape"] = True
    if args.hidden_prior_clips or args.completion is not None:
        opts["sequence"] = True
    set_threads(args.threads)
    from ..sequence_cli import add_hidden_prior, fit_sequence_options

    fit_sequence_options(args, opts)
    model = DogModel.load(args.model)
    init, extra = _init(args, model, opts)
    if many:  # many clips (estimators.batch): the same start as one
        if args.hidden_prior_clips:
            raise CLIError("--hidden-prior-clips fits one clip (--joints FILE --out FIT.npz), not many")
        from ..batch import fit_command

        return fit_command(args, {**opts, "init": init, **extra})
    if not (args.joints and args.out):
        raise CLIError("fit needs --joints FILE --out FIT.npz (one clip) or INPUT... --out-dir DIR (many)")
    points, num_joints = model_points(model)
    jf = read_joints(args.joints, points, num_joints)
    _check_footage_rate(model, opts, args.fps or jf.fps)
    if opts.get("sequence") and isinstance(opts.get("sequence_options"), dict) and jf.fps:
        opts["sequence_options"].setdefault("fps", jf.fps)  # --fps, else the joints file's frame rate
    add_hidden_prior(args, model, opts, args.fps or jf.fps or 30.0)
    res = fit_to_joints(model, jf.joints, jf.confidence, progress=args.progress, init=init, **extra, **opts)
    res.save_npz(args.out)
    print(f"fitted {res.num_frames} frames in {res.seconds:.2f} s ({res.frames_per_second:.1f} frames/s); "
          f"{int(res.flagged.sum())} flagged; wrote {args.out}")
    if args.bvh:
        fps = args.fps or jf.fps or 30.0
        where = "--fps" if args.fps else "the joints file" if jf.fps else "default: the joints file gives none"
        res.write_bvh(args.bvh, fps=fps)
        print(f"wrote {args.bvh} (camera space, {fps:g} fps, {where})")
    return 0


def _init(args: argparse.Namespace, model: Any, opts: dict) -> tuple[str, dict]:
    """``fit_to_joints``' ``init`` and (``--refine``) ``refine`` of the command, one clip or many: the dog
    encoder when the file has one (``--init auto``), the multi-start on a clip (``--sequence``, whose
    ``--init encoder`` starts the whole-clip fit from the encoder: ``opts`` gets that start)."""
    from ..dog_encoder import dog_encoder

    if opts.get("sequence"):
        init = "starts"  # a clip: the per-frame start of the sequence path; --init encoder is the window's start
        if args.init == "encoder":
            _encoder_start(model, opts, args.refine)
    else:
        init = ("encoder" if args.fast else args.init if args.init != "auto"
                else "encoder" if dog_encoder(model) is not None else "starts")
    from_encoder = args.init == "encoder" if opts.get("sequence") else init == "encoder"
    if args.refine is not None and not from_encoder:
        raise CLIError("--refine counts iterations after the dog encoder's start: it needs --init encoder (or "
                       "--init auto on a model file with an encoder)" + (" and, with --sequence, the whole-clip fit"
                                                                          if opts.get("sequence") else ""))
    if args.fast:  # the fast setting's refine 0, whatever the encoder's default (a legacy one refines 10)
        return init, {"refine": 0}
    return init, ({"refine": args.refine} if init == "encoder" and args.refine is not None else {})


def _check_footage_rate(model: Any, opts: dict, fps: float | None) -> None:
    """``--footage`` (the per-frame fit's completion network) on a clip at another frame rate than the network's
    (``--fps``, else the joints file's) is refused instead of being read at the wrong rate; a clip with no
    rate is taken as given."""
    if not fps or float(opts.get("completion", 0) or 0) <= 0 or opts.get("sequence"):
        return
    from ..completion import rate_mismatch

    mismatch = rate_mismatch(model, fps)
    if mismatch:
        raise CLIError(f"--footage: {mismatch} (--fps or the joints file)")


def _footage(args: argparse.Namespace, opts: dict) -> dict:
    """``--footage``: the fit options of the fast path for footage under ``opts`` (which override them)."""
    if not args.footage:
        return opts
    from ..temporal_filter import FOOTAGE_OPTIONS

    if args.sequence or args.smoothness or args.completion is not None or args.init == "starts":
        raise CLIError("--footage is the per-frame fast path from the dog encoder: not with --sequence, "
                       "--smoothness, --completion or --init starts")
    return {**FOOTAGE_OPTIONS, **opts}


def _fast(args: argparse.Namespace, opts: dict) -> dict:
    """``--fast``: the fast setting's fit options (:data:`estimators.dog_encoder.FAST_OPTIONS`) under ``opts``."""
    if not args.fast:
        return opts
    from ..dog_encoder import FAST_OPTIONS

    if args.footage or args.sequence or args.smoothness or args.completion is not None or args.init == "starts" \
            or args.refine:
        raise CLIError("--fast is the dog encoder's first network alone, per frame: not with --footage, --sequence, "
                       "--smoothness, --completion, --init starts or --refine")
    return {**{k: v for k, v in FAST_OPTIONS.items() if k not in ("init", "refine")}, **opts}


def _encoder_start(model: Any, opts: dict, refine: int | None) -> None:
    """``--init encoder`` with ``--sequence``: the whole-clip fit from the encoder's start
    (``SequenceOptions.start``, ``start_refine`` = ``--refine``); the per-frame smoothing has no such start."""
    from ..sequence import whole_clip_fit

    so = opts.setdefault("sequence_options", {})
    if not whole_clip_fit(model, so):
        raise CLIError("--init encoder with --sequence needs the whole-clip fit: a model trained with --dynamics, "
                       "or --sequence-options '{\"dynamics_weight\": 0}'")
    so.setdefault("start", "encoder")
    if refine is not None:
        so.setdefault("start_refine", refine)


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``hgplvm fit`` to the subparsers ``sub``."""
    f = add_command(sub, "fit", "fit a model to 3D joints (.npz, .npy, .csv or .json), one clip or many",
                    epilog="Joints files: .npz with joints (T, P, 3) m [confidence (T, P), joint_names, fps]; .npy of "
                           "joints; .csv with a header <point>_x,<point>_y,<point>_z[,<point>_confidence][,time]; "
                           ".json {\"joints\": T x P x 3 (null = missing), \"confidence\", \"names\", \"fps\"}. "
                           "Named points are matched to the model's (see estimators.joints_file). Many clips: "
                           "INPUT... --out-dir DIR (estimators.batch).")
    f.add_argument("--model", required=True, help="trained model file (.safetensors from hgplvm train)")
    f.add_argument("--joints", default=None, help="3D joints of one clip in metres, camera space (layouts below)")
    f.add_argument("--out", default=None, help="fitted result of one clip (.npz)")
    f.add_argument("--bvh", default=None, help="also write the fitted motion as BVH")
    f.add_argument("--fps", type=float_at_least(0.0, open_=True), default=None,
                   help="frame rate written to the BVH (default: the joints file's, else 30)")
    f.add_argument("--free", choices=("all", "root", "none"), default=None,
                   help="latents fitted: every node's, the root's, or none (nearest training pose; default all)")
    f.add_argument("--rotation", choices=("yaw", "full"), default=None,
                   help="'yaw' (default): about --up, for a level camera; 'full': any camera orientation")
    f.add_argument("--up", type=up_axis_arg, default=None, help="camera-space up axis as x,y,z (default 0,1,0; a "
                   "level camera with image y pointing down: 0,-1,0)")
    f.add_argument("--loss", choices=("squared", "huber", "geman_mcclure"), default=None,
                   help="data term (default huber)")
    f.add_argument("--sequence", action="store_true", help="frames are consecutive: on a model trained with --dynamics "
                   "a whole-clip fit (overlapping windows, velocity and acceleration priors; the learnt dynamics' "
                   "weight is the --sequence-options field dynamics_weight, 0 by default: chosen on training "
                   "windows, see bench/RESULTS.md), else per-frame fits from neighbour starts, smoothed")
    f.add_argument("--smoothness", type=float_at_least(0.0), default=0.0,
                   help="temporal smoothness weight (implies --sequence)")
    f.add_argument("--estimate-shape", action="store_true", help="estimate the skeleton with the shape model")
    f.add_argument("--options", type=json_object, default=None, help="FitOptions fields as a JSON object")
    f.add_argument("--init", choices=("auto", "encoder", "starts"), default="auto",
                   help="start from the model's dog encoder or the multi-start (auto: the encoder when the file has "
                        "one; with --sequence the multi-start, and 'encoder' starts the whole-clip fit from it)")
    f.add_argument("--refine", type=int_at_least(0), default=None,
                   help="L-BFGS iterations after the encoder (0: the encoder alone)")
    f.add_argument("--fast", action="store_true",
                   help="the fastest setting (~7500 frames/s on a core in 4-s windows, ~11000 on many frames at once, "
                        "~0.4 mm behind the default): the dog encoder's first network alone, the reported objective not computed (NaN "
                        "in the output); estimators.dog_encoder.FAST_OPTIONS")
    f.add_argument("--footage", action="store_true",
                   help="a clip of footage, fast (1000+ frames/s): the fit options of "
                        "estimators.temporal_filter.FOOTAGE_OPTIONS (input median, completion, the encoder, a filter "
                        "over time, the pose moved onto the points network); needs a model file with the dog encoder, "
                        "a completion and a points network (hgplvm train-encoder --completion / --points)")
    from ..sequence_cli import add_fit_arguments

    add_fit_arguments(f)
    add_common(f)
    f.set_defaults(func=run)
    return f
