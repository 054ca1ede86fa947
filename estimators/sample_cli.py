"""Command line of sampling-based uncertainty: ``hgplvm sample``.

``add_sample_command(subparsers)`` adds the ``sample`` command to an argparse parser (the project's
``hgplvm`` command); ``python -m estimators.sample_cli ...`` runs it alone.

``hgplvm sample MODEL JOINTS --out SAMPLES.npz`` fits the frames of ``JOINTS`` (an ``.npz`` with ``joints``
(T, P, 3) metres, NaN = missing, and optionally ``confidence`` (T, P), as ``hgplvm frontend predict``
writes; or an ``.npy`` of joints), samples each frame's pose posterior with emcee
(:func:`estimators.sampling.sample_pose_posterior`), writes the samples (:meth:`PosteriorSamples.save`)
and prints a summary; ``--summary`` also writes it as JSON (per frame: acceptance, autocorrelation times,
effective sample sizes, per-joint standard deviations and RMS spread in mm).

Calibrated uncertainty needs the prior's own error on clips it never saw. ``hgplvm train`` makes it by
default (``--model-error-folds K``: K cheap fold models, each scored on the training clips it left out,
:func:`estimators.sampling.train_model_error`) and stores it in the model file; ``hgplvm sample`` uses
that stored model error unless another is given. For a model file without one, the way to measure it
is **leave-clips-out** (:func:`estimators.sampling.leave_clips_out_model_error`): train fold models the
same way as MODEL but each without some training clips (``hgplvm train CLIPS... --frames N``, e.g. five
folds of every 5th clip, ``N`` scaled to keep the frame spacing), then
``--model-error-folds FOLD0.safetensors ... --model-error-clips TRAIN_DIR``: every fold model is fitted to
the training clips it left out (every ``--model-error-every``-th frame) and the errors are pooled.
``--model-error-from CLIPS`` measures the error of MODEL itself on clips it was never trained on (its own
training clips are refused: frames between its training frames are far easier than a new clip).
``--save-model-error`` keeps the measurement, ``--model-error FILE.npz`` reuses it (``bench/
bench_sampling.py --save-model-error`` writes one); ``--model-error none`` (the default when nothing is
stored or given, with a warning) takes the prior as exact and is over-confident.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_model_error_training_options", "add_sample_command", "check_model_error_options", "main", "read_joints", "summary_dict",
           "train_and_store_model_error"]

#: Defaults of ``hgplvm train``'s model error (folds; a fold model's frames and iterations are capped so that
#: the model error costs a small share of the training: bench/RESULTS.md, "calibrated uncertainty by default").
MODEL_ERROR_FOLDS = 5
MODEL_ERROR_MAX_FRAMES = 500
MODEL_ERROR_MAX_ITERS = 100


def read_joints(path: str | os.PathLike[str], model: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Joints ``(T, P, 3)`` and confidences ``(T, P)`` (or None) of a joints file (``.npz``, ``.npy``,
    ``.csv`` or ``.json``; layouts in :mod:`estimators.joints_file`); with ``model`` (a dog model), a file
    that names its points is put in the model's point order, as ``hgplvm fit --joints`` does."""
    from .joints_file import model_points
    from .joints_file import read_joints as read_joints_file

    jf = read_joints_file(path, *model_points(model)) if model is not None else read_joints_file(path)
    return jf.joints, jf.confidence


def _frames(spec: str | None, T: int) -> np.ndarray:
    """Frame indices of ``"3"``, ``"0:10"``, ``"0:100:10"`` or ``"1,4,9"`` (None: all)."""
    if spec is None:
        return np.arange(T)
    try:
        if ":" in spec:
            parts = [int(v) if v else None for v in spec.split(":")]
            idx = np.arange(T)[slice(*parts)]
        else:
            idx = np.array([int(v) for v in spec.split(",")])
    except ValueError:
        raise ValueError(f"--frames: cannot read {spec!r}; use 3, 0:10, 0:100:10 or 1,4,9") from None
    if idx.size == 0 or (idx < 0).any() or (idx >= T).any():
        raise ValueError(f"--frames {spec!r} selects no frame or a frame outside 0..{T - 1}")
    return idx


def summary_dict(res: Any, frames: Sequence[int] | np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    """JSON-able summary of :class:`estimators.sampling.PosteriorSamples` of a pose posterior."""
    out: dict[str, Any] = {
        "parameters": list(res.parameter_names), "walkers": res.num_walkers, "info": res.info, "frames": [],
        "points": list(names),
    }
    std = res.joint_std * 1000
    spread = res.joint_spread * 1000
    for i, f in enumerate(frames):
        out["frames"].append({
            "frame": int(f),
            "acceptance": float(res.mean_acceptance[i]),
            "autocorr_time": {"min": float(res.autocorr_time[i].min()), "max": float(res.autocorr_time[i].max())},
            "ess": {"min": float(res.effective_sample_size[i].min()),
                    "median": float(np.median(res.effective_sample_size[i]))},
            "autocorr_reliable": bool(res.autocorr_reliable[i]),
            "joint_std_mm": np.round(std[i], 2).tolist(),
            "joint_spread_mm": np.round(spread[i], 2).tolist(),
        })
    return out


def _write_json(path: Path, data: Any) -> None:
    from ._files import atomic_write, jsonable

    with atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(jsonable(data), f, indent=1)


def add_model_error_training_options(p: argparse.ArgumentParser, int_at_least: Any) -> None:
    """``hgplvm train``'s options of the model error made at training time (stored in the model file)."""
    p.add_argument("--model-error-folds", type=int_at_least(0), default=None,
                   help="leave-clips-out folds of the model error stored in the model file, which `hgplvm sample` "
                        f"uses for calibrated uncertainty (0: none; default {MODEL_ERROR_FOLDS}, or none with a "
                        "warning when the clips are too few or too short)")
    p.add_argument("--model-error-frames", type=int_at_least(2), default=None,
                   help=f"frames of a fold model (scaled by the share of clips it keeps; default min(--frames, "
                        f"{MODEL_ERROR_MAX_FRAMES}))")
    p.add_argument("--model-error-iters", type=int_at_least(1), default=None,
                   help=f"L-BFGS iterations of a fold model (default min(--iters, {MODEL_ERROR_MAX_ITERS}))")
    p.add_argument("--model-error-every", type=int_at_least(1), default=10,
                   help="score a fold model on every n-th frame of the clips it left out")


def check_model_error_options(args: argparse.Namespace, motions: Sequence[Any]) -> None:
    """Before ``hgplvm train`` trains anything: ``ValueError`` if the model error folds asked for cannot be
    made; without ``--model-error-folds`` the default folds, or none (with a warning) if the clips cannot
    give them (``args.model_error_folds`` is set to what will be done)."""
    from .sampling.model_error import leave_clips_out_splits

    asked = args.model_error_folds
    K = MODEL_ERROR_FOLDS if asked is None else asked
    if not K:
        return
    try:
        leave_clips_out_splits(motions, K)
    except ValueError as e:
        if asked is not None:
            raise ValueError(f"--model-error-folds {asked}: {e} (or --model-error-folds 0)") from None
        print(f"hgplvm train: warning: no model error ({e}); `hgplvm sample` with this model will be over-confident",
              file=sys.stderr)
        K = 0
    args.model_error_folds = K


def train_and_store_model_error(args: argparse.Namespace, dm: Any, motions: Sequence[Any], *, tree: Any,
                                options: dict[str, Any]) -> int:
    """After ``hgplvm train`` saved ``dm`` to ``args.out``: make the leave-clips-out model error
    (:func:`estimators.sampling.train_model_error`) and save the model again with it."""
    import time

    from .sampling.model_error import train_model_error

    K = min(args.model_error_folds, len({str(m.name) for m in motions}))
    n = args.model_error_frames or (min(args.frames, MODEL_ERROR_MAX_FRAMES) if args.every is None else None)
    iters = args.model_error_iters or min(max(args.iters, 1), MODEL_ERROR_MAX_ITERS)
    main_secs = float(dm.info.get("train_seconds", 0.0))
    run = {"run": args.run} if getattr(args, "run", None) else {}  # fold models trained like the model
    print(f"model error (for `hgplvm sample`; --model-error-folds 0 turns it off): {K} fold models of about "
          f"{n if n is not None else 'every --every-th'} x {K - 1}/{K} frames, {iters} iterations each, each "
          f"scored on every {args.model_error_every}th frame of the clips it leaves out (about "
          f"{sum(m.num_frames for m in motions) // args.model_error_every} frames in all, each fitted twice: "
          "all points seen, one leg hidden)", flush=True)

    def hook(model: Any) -> None:
        t = []
        for _ in range(2):
            t1 = time.perf_counter()
            (-model.log_joint() / model.num_frames).backward()
            t.append(time.perf_counter() - t1)
        for q in model.parameters():
            q.grad = None
        from .cli.train import EVALS_PER_ITERATION, format_seconds

        est = t[-1] * iters * EVALS_PER_ITERATION * K
        print(f"  one fold objective takes {t[-1]:.3f} s: training the {K} folds takes about "
              f"{format_seconds(est)} ({100 * est / max(main_secs, 1e-9):.0f} % of the model's "
              f"{format_seconds(main_secs)}), plus scoring", flush=True)

    try:
        me = train_model_error(motions, folds=K, num_frames=n, max_iter=iters,
                               score_every=args.model_error_every,
                               progress=args.progress, on_fold_start=hook, log=lambda s: print("  " + s, flush=True),
                               tree=tree, latent_dims=args.latent_dims, every=None if n is not None else args.every,
                               model_options=options, seed=args.seed, **run)
    except KeyboardInterrupt:
        print(f"hgplvm train: interrupted: {args.out} has no model error", file=sys.stderr)
        return 130
    dm.model_error = me
    dm.info["model_error"] = {k: me.info[k] for k in ("method", "fold_recipe", "frames", "mean_error_mm", "seconds")}
    dm.save(args.out)
    print(f"model error from {me.info['frames']} left-out frames of {len(me.info['clips'])} clips: mean error "
          f"{me.info['mean_error_mm']:.1f} mm (seen), {me.info['occluded']['mean_error_mm']:.1f} mm (leg hidden); "
          f"{me.info['seconds']:.0f} s ({100 * me.info['seconds'] / max(main_secs, 1e-9):.0f} % of the training); "
          f"stored in {args.out}")
    return 0


def _check_model_error_options(args: argparse.Namespace) -> None:
    """The model-error options that only one way of getting it reads: a clear error instead of ignoring one."""
    measured = bool(args.model_error_folds or args.model_error_from)
    if args.model_error_folds and args.model_error_from:
        raise ValueError("--model-error-folds and --model-error-from are two ways to measure the model error: give one")
    if args.model_error is not None and measured:
        raise ValueError("--model-error takes a stored model error; --model-error-folds / --model-error-from measure "
                         "one: give one of them")
    if args.model_error_clips and not args.model_error_folds:
        raise ValueError("--model-error-clips are the fold models' clips: they need --model-error-folds")
    if args.noise != "student_t" and args.df != 4.0:
        raise ValueError("--df is the Student-t noise's: it needs --noise student_t")
    if args.free == "root" and args.tree_variance != "exact":
        raise ValueError("--tree-variance is the internal nodes' (--free all): with --free root they are not sampled")
    if args.save_model_error and not measured:
        raise ValueError("--save-model-error writes a measured model error: it needs --model-error-folds or "
                         "--model-error-from")


def _cmd_sample(args: argparse.Namespace) -> int:
    import torch

    from .dog import DogModel
    from .sampling import ModelErrorCovariance, sample_pose_posterior

    _check_model_error_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = DogModel.load(args.model)
    X, C = read_joints(args.joints, model)
    idx = _frames(args.frames, X.shape[0])
    X = X[idx]
    C = None if C is None else C[idx]
    sigma = args.sigma[0] if len(args.sigma) == 1 else tuple(args.sigma)
    if len(args.sigma) not in (1, 3):
        raise ValueError(f"--sigma takes 1 or 3 values (m), got {len(args.sigma)}")
    me: Any = args.model_error
    if me is None and not (args.model_error_folds or args.model_error_from):
        if model.model_error is not None:
            me = model.model_error
            print(f"model error: the one stored in {args.model} ({me.info.get('method', '?')}, "
                  f"{me.info.get('frames', '?')} frames)", flush=True)
        else:
            me = "none"
    if args.model_error_folds or args.model_error_from:
        from .dog import read_motions
        from .sampling import (
            estimate_model_error,
            leave_clips_out_folds,
            leave_clips_out_model_error,
        )

        if args.model_error_folds:
            if not args.model_error_clips:
                raise ValueError("--model-error-folds needs --model-error-clips (the training clips)")
            folds = leave_clips_out_folds(args.model_error_folds, read_motions(args.model_error_clips),
                                          every=args.model_error_every)
            me = leave_clips_out_model_error(folds, sigma=sigma, progress=not args.no_progress)
            what = f"leave-clips-out over {len(folds)} fold model(s), {len(me.info['clips'])} left-out clips"
        else:
            held = [m.subsample(args.model_error_every) for m in read_motions(args.model_error_from)]
            me = estimate_model_error(model, held, sigma=sigma, progress=not args.no_progress)
            what = f"{len(held)} clip(s) the model never saw"
        print(f"model error from {me.info['frames']} frames ({what}): mean error "
              f"{me.info['mean_error_mm']:.1f} mm (seen), {me.info['occluded']['mean_error_mm']:.1f} mm (leg hidden)")
        if args.save_model_error:
            me.save(args.save_model_error)
            print(f"wrote {args.save_model_error}")
    elif isinstance(me, str) and me not in ("none", "gp"):
        me = ModelErrorCovariance.load(me)
    elif me == "none":
        if args.model_error is None:
            print(f"hgplvm sample: warning: {args.model} stores no model error (train it with `hgplvm train "
                  "--model-error-folds K`) and none was given: the prior is taken as exact and the credible "
                  "regions are too small", file=sys.stderr)
        else:
            print("hgplvm sample: warning: --model-error none: the prior is taken as exact and the credible regions "
                  "are too small", file=sys.stderr)
    res = sample_pose_posterior(
        model, X, C, sigma=sigma, noise=args.noise, df=args.df, weights=args.weights, free=args.free,
        rotation=args.rotation, tree_variance=args.tree_variance, model_error=me, shape=args.shape,
        walkers=args.walkers, steps=args.steps, burn=args.burn, thin_by=args.thin_by, seed=args.seed,
        backend=args.hdf5, progress=not args.no_progress,
    )
    res.info["frames_of_input"] = idx.tolist()
    res.info["model_file"] = str(args.model)
    res.info["joints_file"] = str(args.joints)
    res.save(args.out)
    sk = model.skeleton
    names = list(sk.names) + (list(sk.end_site_names) if X.shape[1] > sk.num_joints else [])
    print(res.summary(names))
    print(f"wrote {args.out}" + (f" and {args.hdf5}" if args.hdf5 else ""))
    if args.summary:
        _write_json(Path(args.summary), summary_dict(res, idx, names))
        print(f"wrote {args.summary}")
    return 0


def add_sample_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``sample`` (model + joints -> posterior samples + summary) to an argparse subparsers object."""
    p = subparsers.add_parser(
        "sample", help="emcee posterior of fitted poses: per-joint uncertainty",
        description="Fit frames of 3D joints with a trained motion prior and sample each frame's pose "
                    "posterior with emcee (estimators.sampling.sample_pose_posterior).")
    p.add_argument("model", help="trained model file (.safetensors written by DogModel.save / hgplvm train)")
    p.add_argument("joints", help=".npz with joints (T, P, 3) m [and confidence (T, P)], or .npy of joints")
    p.add_argument("--out", required=True, help="samples file to write (.npz)")
    p.add_argument("--summary", default=None, help="also write the summary as JSON here")
    p.add_argument("--frames", default=None, help="frames to sample: 3, 0:10, 0:100:10 or 1,4,9 (default all)")
    p.add_argument("--sigma", type=float, nargs="+", default=[0.02, 0.02, 0.04],
                   help="noise scale (m): one value or x y z (default 0.02 0.02 0.04)")
    p.add_argument("--noise", choices=("gaussian", "student_t"), default="gaussian", help="noise distribution")
    p.add_argument("--df", type=float, default=4.0, help="Student-t degrees of freedom")
    p.add_argument("--weights", choices=("confidence", "fit"), default="confidence",
                   help="likelihood weight per joint: the confidence, or W1*W2*confidence as the fit")
    p.add_argument("--free", choices=("all", "root"), default="all", help="latents to sample")
    p.add_argument("--rotation", choices=("yaw", "full", "fixed"), default="yaw",
                   help="sampled rotation (fixed: rigid transform held at the fit)")
    p.add_argument("--tree-variance", choices=("exact", "map"), default="exact",
                   help="internal nodes' predictive variances at the samples (exact) or held at the MAP (map)")
    p.add_argument("--model-error", default=None,
                   help="none, gp, or a .npz written by ModelErrorCovariance.save (e.g. by --save-model-error); "
                        "default: the model error stored in MODEL by `hgplvm train`, else none (with a warning)")
    p.add_argument("--model-error-folds", nargs="+", default=None, metavar="MODEL",
                   help="leave-clips-out model error (the default way): fold models trained like MODEL without "
                        "some training clips; each is fitted to the --model-error-clips it left out")
    p.add_argument("--model-error-clips", nargs="+", default=None, metavar="BVH",
                   help="the training clips (files/folders) for --model-error-folds (never test data)")
    p.add_argument("--model-error-from", nargs="+", default=None, metavar="BVH",
                   help="measure MODEL's own error on these clips (clips it was NOT trained on; never test "
                        "data) and use it")
    p.add_argument("--model-error-every", type=int, default=10,
                   help="use every n-th frame of the model-error clips")
    p.add_argument("--save-model-error", default=None, help="write the measured model error (.npz) here")
    p.add_argument("--shape", action="store_true", help="also sample the shape coefficients")
    p.add_argument("--walkers", type=int, default=None, help="default max(32, 2 n + 2)")
    p.add_argument("--steps", type=int, default=2000, help="emcee steps per walker")
    p.add_argument("--burn", type=int, default=None, help="stored steps discarded (default steps // 4)")
    p.add_argument("--thin-by", type=int, default=1, help="keep every n-th step")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--hdf5", default=None, help="emcee HDF5 backend file (needs h5py: the 'sampling' extra)")
    from .cli._args import threads_arg

    p.add_argument("--threads", type=threads_arg, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_sample, sample_func=_cmd_sample)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sample``; ``argv`` without the leading ``sample`` (it is accepted too). The ``hgplvm`` command
    line's own handling applies: exit 2 with one line for bad input, 1 for anything unexpected, 130 on Ctrl-C."""
    from .cli import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv)
    return cli_main(["sample", *(argv[1:] if argv and argv[0] == "sample" else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
