"""The ``hgplvm`` command line, thin over the library.

- ``hgplvm train [BVH files or folders] --out MODEL``: train a motion prior (the dog tree, a flat GPLVM or a
  JSON spec) on BVH clips, or on the built-in procedural gaits when no data is given; it prints an estimate
  of the training time before it starts, and Ctrl-C saves the best state so far;
- ``hgplvm fit --model MODEL --joints FILE --out FIT.npz [--bvh FIT.bvh]``: fit a model to 3D joints
  (``.npz``, ``.npy``, ``.csv`` or ``.json``; layouts in :mod:`estimators.joints_file`);
  ``hgplvm fit --model MODEL INPUT... --out-dir DIR [--scheduler serial|local|ADDRESS] [--workers N]``:
  many clips, one task per clip, on Dask (:mod:`estimators.batch`);
- ``hgplvm evaluate --model MODEL --clips DIR --json OUT [--scheduler ...]``: the evaluation protocol
  (docs/evaluation.md; with ``--scheduler`` one task per clip and seed);
- ``hgplvm demo``: train on the procedural gaits (or ``--data DIR``), fit simulated noisy joints of held-out
  motion, print the metric table, write a latent-space plot, a fitted-vs-true pose figure and a BVH;
- ``hgplvm frontend ...``: the keypoint frontend (when :mod:`estimators.frontend` is installed);
- ``hgplvm sample ...``: emcee posterior samples of fitted poses (:mod:`estimators.sample_cli`).

Arguments are checked before any work (numbers, JSON, output paths); nothing heavy (torch) is imported
for ``--help``. Errors: a library error (``ValueError`` and its subclasses, ``OSError``, unreadable files)
prints one line on stderr and exits 2; any other exception prints one line and exits 1; Ctrl-C exits 130;
``--debug`` (or ``HGPLVM_DEBUG=1``) shows the traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "PLUGINS", "CLIError"]


class CLIError(ValueError):
    """Bad command-line input (a value, a JSON argument, an output path)."""


# ---------------------------------------------------------------------------------------------- arguments
# argparse "type" functions: they run while the command line is parsed, before any work.
def _int_at_least(lo: int, hi: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"from {lo} to {hi}"
            raise argparse.ArgumentTypeError(f"must be an integer {rng}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


def _float_at_least(lo: float, *, open_: bool = False, hi: float = 1e6) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < lo or (open_ and v == lo):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>' if open_ else '>='} {lo:g}, got {text!r}")
        if v > hi:
            raise argparse.ArgumentTypeError(f"must be at most {hi:g}, got {text!r}")
        return v

    parse.__name__ = "number"
    return parse


def _max_threads() -> int:
    return max(1, os.cpu_count() or 1)


def _threads_arg(text: str) -> int:
    return _int_at_least(1, _max_threads())(text)


def _latent_dims(text: str) -> int | dict[str, int]:
    """``3`` (every node) or ``name=q,...``; each q an integer from 1 to 64."""
    text = text.strip()
    if "=" not in text:
        try:
            q = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer or name=q,...; got {text!r}") from None
        if not 1 <= q <= 64:
            raise argparse.ArgumentTypeError(f"latent dimension must be from 1 to 64, got {q}")
        return q
    out: dict[str, int] = {}
    for item in text.split(","):
        name, _, q = item.partition("=")
        try:
            v = int(q)
        except ValueError:
            raise argparse.ArgumentTypeError(f"bad entry {item!r} (use name=q, q an integer)") from None
        if not name.strip() or not 1 <= v <= 64:
            raise argparse.ArgumentTypeError(f"bad entry {item!r} (a node name and q from 1 to 64)")
        out[name.strip()] = v
    return out


def _int_list(text: str) -> list[int]:
    try:
        out = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError("needs at least one integer")
    return out


def _name_list(text: str) -> list[str]:
    out = [s.strip() for s in text.split(",") if s.strip()]
    if not out:
        raise argparse.ArgumentTypeError("needs at least one name")
    return out


def _up_axis(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(s) for s in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v) or not any(v):
        raise argparse.ArgumentTypeError(f"must be three finite numbers x,y,z, not all 0; got {text!r}")
    return v  # type: ignore[return-value]


def _json_object(text: str) -> dict[str, Any]:
    """A JSON object given as text or as the path of a JSON file."""
    try:
        is_file = len(text) < 4096 and Path(text).is_file()
    except OSError:  # a name too long for the file system: JSON text
        is_file = False
    try:
        raw = Path(text).read_text() if is_file else text
    except (OSError, UnicodeDecodeError) as e:
        raise argparse.ArgumentTypeError(f"cannot read {text}: {e}") from None
    if len(raw) > 1_000_000:
        raise argparse.ArgumentTypeError("JSON argument over 1 MB")
    try:
        d = json.loads(raw)
    except (json.JSONDecodeError, RecursionError) as e:
        raise argparse.ArgumentTypeError(f"not valid JSON (nor a JSON file): {e}") from None
    if not isinstance(d, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object {{...}}, got {type(d).__name__}")
    return d


def _tree_arg(text: str) -> str | dict[str, Any]:
    return text if text in ("dog", "flat") else _json_object(text)


def _noise_arg(text: str) -> str | dict[str, Any]:
    return text if text.isidentifier() else _json_object(text)


def _dataclass_kwargs(cls: Any, d: Mapping[str, Any], what: str, *, positive: Sequence[str] = ()) -> dict[str, Any]:
    """Check ``d`` against the fields of dataclass ``cls``: known keys, values of the defaults' types,
    numbers finite and >= 0 (> 0 for ``positive``; an integer field that must count something >= 1)."""
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise CLIError(f"{what}: unknown key(s) {unknown}; known: {sorted(fields)}")

    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    for k, v in d.items():
        f = fields[k]
        default = f.default if f.default is not dataclasses.MISSING else None
        if isinstance(default, bool):
            ok = isinstance(v, bool)
        elif isinstance(default, int):
            ok = isinstance(v, int) and not isinstance(v, bool) and v >= (1 if k in positive else 0)
        elif isinstance(default, float):
            ok = number(v) and math.isfinite(v) and (v > 0 if k in positive else v >= 0)
            if not ok and isinstance(v, list):  # a per-axis value (sigma, up)
                ok = len(v) == 3 and all(number(x) and math.isfinite(x) for x in v)
        elif isinstance(default, tuple) and all(number(x) for x in default):
            ok = isinstance(v, list) and len(v) == len(default) and all(number(x) and math.isfinite(x) for x in v)
        elif isinstance(default, tuple):  # e.g. groups of names: the class checks the contents
            ok = isinstance(v, list)
        elif isinstance(default, str):
            ok = isinstance(v, str)
        else:
            ok = v is None or number(v) or isinstance(v, (str, bool, list))
        if not ok:
            kind = {bool: "boolean", int: "integer", float: "number", tuple: "list of numbers", str: "string"}.get(
                type(default), "value")
            bound = " >= 1" if k in positive and isinstance(default, int) else " > 0" if k in positive else ""
            raise CLIError(f"{what}: {k!r} must be {'an' if kind[0] == 'i' else 'a'} {kind}{bound} (default {default!r}), got {v!r}")
    def frozen(v: Any) -> Any:
        return tuple(frozen(x) for x in v) if isinstance(v, list) else v

    return {k: frozen(v) for k, v in d.items()}


#: FitOptions fields that count something or scale something and must be positive
_FIT_POSITIVE = ("sigma", "loss_scale", "starts", "candidates", "hypotheses", "temperature", "history", "tol",
                 "chunk", "w2_scale")


def _fit_options(d: Mapping[str, Any], what: str) -> dict[str, Any]:
    from .fitting import FitOptions

    return _dataclass_kwargs(FitOptions, d, what, positive=_FIT_POSITIVE)


# ---------------------------------------------------------------------------------------------- paths
def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and a.samefile(b))
    except OSError:
        return False


def _check_output(path: str | None, what: str, *, inputs: Sequence[str | Path] = (), folder: bool = False) -> None:
    """Refuse an output path that would fail or destroy something, before any work: empty, a folder where
    a file is wanted (or a file where a folder is), one of the inputs, or a place that cannot be written."""
    if path is None:
        return
    if not str(path).strip():
        raise CLIError(f"{what}: empty path")
    p = Path(path)
    if folder:
        if p.exists() and not p.is_dir():
            raise CLIError(f"{what} {p}: exists and is not a folder")
    elif p.is_dir():
        raise CLIError(f"{what} {p}: is a folder; give a file name")
    for i in inputs:
        q = Path(i)
        if _same(p, q):
            raise CLIError(f"{what} {p}: is also an input ({q}); refusing to overwrite it")
        if not folder and q.is_dir() and p.suffix.lower() in (".bvh", ".amc", ".asf") \
                and p.resolve().is_relative_to(q.resolve()):
            raise CLIError(f"{what} {p}: is inside the input folder {q}; refusing to overwrite a motion file")
    d = p if folder and p.is_dir() else p.parent
    while not d.exists():
        d = d.parent
    if not d.is_dir():
        raise CLIError(f"{what} {p}: {d} is a file, not a folder")
    if not os.access(d, os.W_OK | os.X_OK):
        raise CLIError(f"{what} {p}: cannot write in {d}")
    if p.exists() and not folder and not os.access(p, os.W_OK):
        raise CLIError(f"{what} {p}: the file exists and is not writable")


def _threads(n: int | None) -> None:
    import torch

    if n is not None:
        torch.set_num_threads(n)


def _training_motions(args: argparse.Namespace) -> list[Any]:
    from .dog import procedural_motions, read_motions

    if args.data:
        return read_motions(args.data, progress=args.progress)
    return procedural_motions(args.gaits, duration=args.gait_seconds, seed=args.seed, progress=args.progress)


# ---------------------------------------------------------------------------------------------- train
#: Objective evaluations per L-BFGS iteration (strong Wolfe line search), for the time estimate of
#: ``hgplvm train``; measured on the dog tree (bench/RESULTS.md, "CLI and demo").
EVALS_PER_ITERATION = 1.35


def _format_seconds(s: float) -> str:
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
              f"L-BFGS iterations take about {_format_seconds(est)} (less if it converges; Ctrl-C stops "
              "early and saves the best state so far)", flush=True)

    return hook


def _cmd_train(args: argparse.Namespace) -> int:
    _check_output(args.out, "--out", inputs=args.data)
    from .dog import train_dog_model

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
    _threads(args.threads)
    motions = _training_motions(args)
    if args.dynamics:
        from .sequence_cli import dynamics_arg

        options = dict(options or {})
        options.setdefault("dynamics", dynamics_arg(args.dynamics))
    from .sample_cli import check_model_error_options

    check_model_error_options(args, motions)
    t0 = time.perf_counter()
    dm = train_dog_model(motions, tree=tree, latent_dims=args.latent_dims, num_frames=args.frames,
                         every=args.every, run=args.run, max_iter=args.iters, model_options=options, seed=args.seed,
                         checkpoint=args.out if args.checkpoint_every else None,
                         checkpoint_every=args.checkpoint_every or 25, progress=args.progress,
                         on_start=_time_estimate(args.iters), keep_on_interrupt=True)
    dm.info["source"] = [str(p) for p in args.data] if args.data else f"procedural gaits ({args.gaits} clips)"
    if args.encoder and dm.info["status"] != "interrupted":  # the dog encoder, from the same clips
        from .dog_encoder import train_encoder_into

        train_encoder_into(dm, motions, progress=args.progress)
    dm.save(args.out)
    if dm.info["status"] == "interrupted":
        print(f"hgplvm train: interrupted after {dm.info['iterations']} iterations; saved the best state so far "
              f"to {args.out}", file=sys.stderr)
        return 130
    print(dm.prior.summary() if hasattr(dm.prior, "summary") else dm.kind)
    print(f"trained on {dm.info['num_frames']} frames in {time.perf_counter() - t0:.1f} s "
          f"({dm.info['iterations']} iterations, {dm.info['status']}); saved {args.out}")
    if args.model_error_folds:
        from .sample_cli import train_and_store_model_error

        return train_and_store_model_error(args, dm, motions, tree=tree, options=options)
    return 0


# ---------------------------------------------------------------------------------------------- fit
def _model_points(model: Any) -> tuple[list[tuple[str, ...]], int]:
    """The model's points with their accepted names (end sites: ``<parent>Site`` or ``<parent>_end``)."""
    sk = model.skeleton
    points = [(n,) for n in sk.names]
    points += [(e, sk.names[p] + "_end") for e, p in zip(sk.end_site_names, sk.end_site_parents.tolist(), strict=True)]
    return points, len(sk.names)


def _cmd_fit(args: argparse.Namespace) -> int:
    _check_output(args.out, "--out", inputs=[p for p in (args.model, args.joints) if p])
    _check_output(args.bvh, "--bvh", inputs=[p for p in (args.model, args.joints, args.out) if p])
    from .dog import DogModel
    from .fitting import fit_to_joints
    from .joints_file import read_joints

    opts = _fit_options(args.options or {}, "--options")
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
    _threads(args.threads)
    from .sequence_cli import fit_sequence_options

    fit_sequence_options(args, opts)
    if args.inputs or args.out_dir or args.scheduler:  # many clips (estimators.batch)
        from .batch import fit_command

        return fit_command(args, opts)
    if not (args.joints and args.out):
        raise CLIError("fit needs --joints FILE --out FIT.npz (one clip) or INPUT... --out-dir DIR (many)")
    model = DogModel.load(args.model)
    points, num_joints = _model_points(model)
    jf = read_joints(args.joints, points, num_joints)
    from .dog_encoder import dog_encoder

    init = args.init if args.init != "auto" else ("encoder" if dog_encoder(model) is not None else "starts")
    extra = {"refine": args.refine} if init == "encoder" and args.refine is not None else {}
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


# ---------------------------------------------------------------------------------------------- evaluate
def _cmd_evaluate(args: argparse.Namespace) -> int:
    _check_output(args.json, "--json", inputs=[args.model, args.clips])
    if getattr(args, "protocol", "frames") == "sequence":
        from .evaluate_sequence import run_cli

        return run_cli(args)
    import inspect

    from .baselines import pose_library
    from .dog import DogModel, read_motions
    from .evaluate import default_methods, evaluate, format_table, write_json
    from .simulate import NOISE_PRESETS, NoiseModel

    known = inspect.signature(default_methods).parameters["names"].default
    bad = [m for m in args.methods if m not in known]
    if bad:
        raise CLIError(f"--methods: unknown method(s) {bad}; known: {', '.join(known)}")
    noise: Any = args.noise
    if isinstance(noise, str):
        if noise not in NOISE_PRESETS:
            raise CLIError(f"--noise: unknown setting {noise!r}; known: {', '.join(NOISE_PRESETS)} (or NoiseModel "
                           "fields as JSON)")
    else:
        noise = NoiseModel(**_dataclass_kwargs(NoiseModel, noise, "--noise"))
    fit_options = _fit_options(args.fit_options or {}, "--fit-options")
    if not Path(args.clips).is_dir():
        raise CLIError(f"--clips {args.clips}: not a folder")
    _threads(args.threads)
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
        from .batch import evaluate_many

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


# ---------------------------------------------------------------------------------------------- demo
#: The demo's held-out procedural clips: each gait's legs with another gait's style (the carriage of the
#: head, tail and spine: tail raise, wag and frequency, head bob, spine bend and flexion; the paw lift,
#: the body's bob and pitch), at a speed and turn of its own: ``(legs' gait, style's gait, speed factor,
#: turn rate rad/s)``. No training clip has these combinations, so no training pose matches a held-out
#: frame as a whole: a pose library must compromise, a prior with a latent space per body part can combine.
DEMO_HELD_OUT = (("walk", "canter", 1.1, 0.3), ("trot", "canter", 1.05, -0.3), ("canter", "walk", 0.95, 0.2))
_CARRIAGE = ("tail_raise", "tail_wag", "tail_frequency", "head_bob", "spine_bend", "spine_flex", "step_height",
             "bob", "pitch")


def demo_held_out_motions(duration: float = 2.0, fps: float = 30.0, seed: int = 1000) -> list[Any]:
    """The demo's held-out procedural clips (:data:`DEMO_HELD_OUT`): ``(legs' gait, carriage's gait,
    speed factor, turn rate rad/s)`` per clip, MANN skeleton."""
    from skeleton import dogs, gaits

    sk = dogs.mann_skeleton()
    out = []
    for k, (legs, carriage, factor, turn) in enumerate(DEMO_HELD_OUT):
        style = {f: getattr(gaits.GAITS[carriage], f) for f in _CARRIAGE}
        out.append(gaits.generate(sk, legs, duration=duration, fps=fps, speed=gaits.GAITS[legs].speed * factor,
                                  turn_rate=turn, heading=0.5 + 2.0 * k, seed=seed + k,
                                  name=f"{legs}_in_{carriage}_style", **style))
    return out


def _demo_summary(methods: Mapping[str, Any]) -> str:
    """One line per fitted method and one on what the figures show (H-GPLVM against nearest neighbour)."""
    lines = []
    for name, m in methods.items():
        if name == "raw":
            lines.append(f"  raw input: {m['mpjpe_visible']:.1f} mm off on the joints it shows (none for hidden ones)")
        else:
            lines.append(f"  {name}: {m['mpjpe']:.1f} mm on all joints, {m['mpjpe_occluded']:.1f} mm on hidden legs "
                         f"({m.get('description', '')})")
    h, n = methods.get("hgplvm"), methods.get("nn")
    if h is not None and n is not None:
        d_all, d_occ = n["mpjpe"] - h["mpjpe"], n["mpjpe_occluded"] - h["mpjpe_occluded"]
        if d_all > 0:
            occ = f"and {d_occ:.1f} mm on hidden legs" if d_occ >= 0 else f"but {-d_occ:.1f} mm farther on hidden legs"
            lines.append(f"what it shows: the H-GPLVM fit is {d_all:.1f} mm nearer the truth than the best-matching "
                         f"training pose on all joints {occ}: no training frame has these "
                         "frames' combination of gait and style, and the tree's per-part latent spaces combine "
                         "what a library of whole poses cannot.")
        else:
            lines.append(f"what it shows: the best-matching training pose is {-d_all:.1f} mm nearer the truth than the "
                         "H-GPLVM fit: these test frames are close copies of training frames, which favours a pose "
                         "library; the prior pays where test poses are new.")
    return "\n".join(lines)


def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from .dog import procedural_motions, read_motions, train_dog_model
    from .evaluate import default_methods, evaluate, format_table, subsample_clips, write_json
    from .fitting import fit_to_joints
    from .plots import latent_space_figure, pose_figure, save_figure
    from .simulate import point_parts, simulate_network

    # one thread unless asked: small exact GPs gain nothing from more, and on a busy machine torch's spinning
    # threads made the demo many times slower
    _check_output(args.out, "--out", inputs=[args.data] if args.data else [], folder=True)
    _threads(args.threads or 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.data:
        motions = read_motions(args.data, progress=True)
        if len(motions) < 2:
            raise ValueError("--data needs at least two BVH clips (one is held out for testing)")
        test = motions[4::5] if len(motions) >= 5 else motions[-1:]
        train = [m for m in motions if all(m is not t for t in test)]
        every = args.every or 20
        source = f"BVH clips in {args.data}: {len(train)} for training, {len(test)} held out"
    else:
        print("generating procedural gaits (walk, trot, canter) ...")
        train = procedural_motions(args.gaits, duration=args.gait_seconds, seed=args.seed, progress=True)
        test = demo_held_out_motions(duration=args.gait_seconds, seed=args.seed + 1000)
        every = args.every or 3
        source = (f"procedural gaits: {len(train)} clips for training; held out: {len(test)} clips of gaits in "
                  "another gait's style (head, tail, spine, paw lift, body bob; " + ", ".join(m.name for m in test)
                  + ")")
    print(source)
    print(f"training the 9-node dog H-GPLVM on {args.frames} frames ({args.iters} L-BFGS iterations) ...")
    model = train_dog_model(train, num_frames=args.frames, max_iter=args.iters, latent_dims=args.latent_dims,
                            seed=args.seed, model_options={"lengthscale_floor": 0.3}, progress=True)
    model.save(out / "dog_model.safetensors")
    print(f"trained in {model.info['train_seconds']:.1f} s; saved {out / 'dog_model.safetensors'}")
    methods = default_methods(model, args.methods, baseline_iter=args.iters, progress=True)
    res = evaluate(methods, test, every=every, seeds=args.seeds, progress=True)
    res["source"] = source
    table = format_table(res)
    print(table)
    summary = _demo_summary(res["methods"])
    if summary:
        print(summary)
        table += "\n" + summary
    write_json(res, out / "results.json")
    (out / "results.txt").write_text(table + "\n")
    # figures of one held-out clip, seed 0
    clip = subsample_clips(test[:1], every)[0]
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(clip.positions(include_end_sites=True), pp, "default", seed=0)
    fit = fit_to_joints(model, sim.joints, sim.confidence)
    fit.write_bvh(out / "fitted.bvh", fps=clip.fps)
    np.savez(out / "fitted_vs_true.npz", fitted=fit.joints, truth=sim.truth, observed=sim.joints)
    root = model.prior.spec.roots[0]
    labels = model.prior.sequences.numpy() if hasattr(model.prior, "sequences") else None
    if labels is not None and not args.data and int(labels.max()) + 1 == len(train):
        labels = np.array([train[i].name.split("_")[0] for i in labels])  # the gait of each training frame
    save_figure(latent_space_figure(model.prior, fitted=fit.latents[root], labels=labels,
                                    title="dog H-GPLVM root latent space (x: fitted held-out frames)"),
                out / "latent_space.png")
    save_figure(pose_figure(sk, sim.truth, fit.joints, sim.joints,
                            title="black: truth, blue: H-GPLVM fit, red: noisy input"), out / "poses.png")
    print(f"wrote {out / 'latent_space.png'}, {out / 'poses.png'}, {out / 'fitted.bvh'}, {out / 'results.json'}")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s")
    return 0


# ---------------------------------------------------------------------------------------------- parser
#: Commands of other modules, added when those modules exist: name -> (module, function(subparsers)).
#: Their modules must import nothing heavy at import time (``hgplvm --help`` loads them all).
PLUGINS = {
    "frontend": ("estimators.frontend.cli", "add_frontend_commands"),
    "sample": ("estimators.sample_cli", "add_sample_command"),
    "explore": ("estimators.explore.cli", "add_parser"),
    "train-encoder": ("estimators.encoder_cli", "add_encoder_command"),
}


class _HelpFormatter(argparse.HelpFormatter):
    """Help with every option's default shown (unless it is None/False or the help already says it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if (action.default is None or action.default is False or action.default == argparse.SUPPRESS
                or "default" in h.lower() or action.nargs == 0
                or (not action.option_strings and action.nargs not in ("?", "*"))):
            return h
        if isinstance(action.default, (list, tuple)):
            return h + " (default: " + " ".join(str(v) for v in action.default).replace("%", "%%") + ")"
        return h + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """The project's parser class: the help formatter above, for every (sub)command, plugins' included."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hgplvm")
    except PackageNotFoundError:
        return "unknown (not installed)"


def _add(sub: Any, name: str, text: str, epilog: str | None = None) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".", epilog=epilog)


def build_parser(include: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``hgplvm`` parser; ``include`` names the plugin commands to add (default all that exist)."""
    parser = _Parser(prog="hgplvm", description="Hierarchical GP-LVM motion priors for dogs: train, fit to "
                     "3D joints, evaluate, demo.", epilog="Run 'hgplvm COMMAND --help' for a command's options.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--threads", type=_threads_arg, default=None,
                       help=f"torch CPU threads, 1 to {_max_threads()} (1 is fastest on a busy machine; "
                            "default: torch's choice)")
        p.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error")

    t = _add(sub, "train", "train a motion prior on BVH clips or the procedural gaits",
             epilog="Training time grows with the cube of --frames: the defaults (2000 frames, 300 iterations) "
                    "take about half an hour on one core; an estimate is printed before training starts. "
                    "Ctrl-C saves the best state so far to --out.")
    t.add_argument("data", nargs="*", help="BVH files or folders (none: the built-in procedural gaits)")
    t.add_argument("--out", required=True, help="model file to write (.safetensors)")
    t.add_argument("--tree", type=_tree_arg, default="dog",
                   help="'dog' (9 nodes), 'flat' (one node) or a JSON tree spec (file or text)")
    t.add_argument("--latent-dims", type=_latent_dims, default=3, help="q of every node, or name=q,...")
    t.add_argument("--iters", type=_int_at_least(0), default=300, help="L-BFGS iterations")
    t.add_argument("--frames", type=_int_at_least(1), default=2000, help="training frames spread evenly over the clips")
    t.add_argument("--every", type=_int_at_least(1), default=None,
                   help="instead of --frames: every k-th frame of each clip")
    t.add_argument("--run", type=_int_at_least(2), default=None,
                   help="--frames as runs of k consecutive frames (--every source frames apart), spread over "
                   "the clips: training sequences for --dynamics")
    t.add_argument("--dynamics", default=None, help="GP dynamics on latents: 'root', node names (a,b,...), "
                   "or JSON {'nodes': [...], 'order': 1|2, 'weight': w} (hgplvm.dynamics)")
    t.add_argument("--gaits", type=_int_at_least(1, 1000), default=12, help="procedural clips when no data is given")
    t.add_argument("--gait-seconds", type=_float_at_least(0.1, hi=600.0), default=2.0,
                   help="length of each procedural clip (s)")
    t.add_argument("--lengthscale-floor", type=_float_at_least(0.0, hi=100.0), default=0.3,
                   help="lower bound of every lengthscale (chosen on held-out training clips; 0 for none)")
    t.add_argument("--options", type=_json_object, default=None,
                   help="HGPLVM options as a JSON object (text or file), e.g. '{\"noise_floor\": 1e-5}'")
    t.add_argument("--checkpoint-every", type=_int_at_least(0), default=0,
                   help="save to --out every k iterations (0: only at the end)")
    t.add_argument("--seed", type=int, default=0, help="random seed (initialisation, procedural gaits)")
    t.add_argument("--encoder", action="store_true",
                   help="also train the dog encoder (fast fitting; see `hgplvm train-encoder`)")
    from .sample_cli import add_model_error_training_options

    add_model_error_training_options(t, _int_at_least)
    common(t)
    t.set_defaults(func=_cmd_train)

    f = _add(sub, "fit", "fit a model to 3D joints (.npz, .npy, .csv or .json), one clip or many",
             epilog="Joints files: .npz with joints (T, P, 3) m [confidence (T, P), joint_names, fps]; .npy of "
                    "joints; .csv with a header <point>_x,<point>_y,<point>_z[,<point>_confidence][,time]; "
                    ".json {\"joints\": T x P x 3 (null = missing), \"confidence\", \"names\", \"fps\"}. "
                    "Named points are matched to the model's (see estimators.joints_file). Many clips: "
                    "INPUT... --out-dir DIR (estimators.batch).")
    f.add_argument("--model", required=True, help="trained model file (.safetensors from hgplvm train)")
    f.add_argument("--joints", default=None, help="3D joints of one clip in metres, camera space (layouts below)")
    f.add_argument("--out", default=None, help="fitted result of one clip (.npz)")
    f.add_argument("--bvh", default=None, help="also write the fitted motion as BVH")
    f.add_argument("--fps", type=_float_at_least(0.0, open_=True), default=None,
                   help="frame rate written to the BVH (default: the joints file's, else 30)")
    f.add_argument("--free", choices=("all", "root", "none"), default=None,
                   help="latents fitted: every node's, the root's, or none (nearest training pose; default all)")
    f.add_argument("--rotation", choices=("yaw", "full"), default=None,
                   help="'yaw' (default): about --up, for a level camera; 'full': any camera orientation")
    f.add_argument("--up", type=_up_axis, default=None, help="camera-space up axis as x,y,z (default 0,1,0; a "
                   "level camera with image y pointing down: 0,-1,0)")
    f.add_argument("--loss", choices=("squared", "huber", "geman_mcclure"), default=None,
                   help="data term (default huber)")
    f.add_argument("--sequence", action="store_true", help="frames are consecutive: a whole-clip fit with the "
                   "model's learnt dynamics (a model trained with --dynamics), else neighbour starts")
    f.add_argument("--smoothness", type=_float_at_least(0.0), default=0.0,
                   help="temporal smoothness weight (implies --sequence)")
    f.add_argument("--estimate-shape", action="store_true", help="estimate the skeleton with the shape model")
    f.add_argument("--options", type=_json_object, default=None, help="FitOptions fields as a JSON object")
    f.add_argument("--init", choices=("auto", "encoder", "starts"), default="auto",
                   help="start from the model's dog encoder or the multi-start (auto: the encoder when the file has one)")
    f.add_argument("--refine", type=_int_at_least(0), default=None,
                   help="L-BFGS iterations after the encoder (0: the encoder alone)")
    from .sequence_cli import add_evaluate_arguments, add_fit_arguments

    add_fit_arguments(f)
    common(f)
    f.set_defaults(func=_cmd_fit)

    e = _add(sub, "evaluate", "the evaluation protocol (simulated network output on test clips)",
             epilog="The protocol is described in docs/evaluation.md.")
    e.add_argument("--model", required=True, help="trained model file (.safetensors)")
    e.add_argument("--clips", required=True, help="folder of test BVH clips")
    e.add_argument("--every", type=_int_at_least(1), default=20, help="test on every k-th frame of each clip")
    e.add_argument("--seeds", type=_int_list, default=[0, 1, 2], help="noise seeds, comma-separated")
    e.add_argument("--methods", type=_name_list, default=["raw", "hgplvm", "hgplvm_root", "flat", "flat_total",
                                                          "pca", "nn"], help="methods, comma-separated")
    e.add_argument("--noise", type=_noise_arg, default="default", help="setting name (default, clean, heavy_tails, "
                   "two_limbs, tail_and_head) or NoiseModel fields as JSON; the protocol's setting is 'default'")
    e.add_argument("--json", default=None, help="write the results here")
    e.add_argument("--flat-model", default=None, help="trained flat GPLVM with the root's latent dimension")
    e.add_argument("--flat-total-model", default=None, help="trained flat GPLVM with the tree's total dimension")
    e.add_argument("--baseline-dir", default=None, help="cache for flat models trained here")
    e.add_argument("--baseline-iter", type=_int_at_least(0), default=300,
                   help="L-BFGS iterations of flat models trained here")
    e.add_argument("--pca-dim", type=_int_at_least(1), default=None, help="PCA components (default: the tree's total q)")
    e.add_argument("--nn-data", default=None, help="BVH folder for the nearest-neighbour poses (default: the "
                   "model's training frames)")
    e.add_argument("--nn-every", type=_int_at_least(1), default=5, help="every k-th frame of --nn-data")
    e.add_argument("--fit-options", type=_json_object, default=None,
                   help="FitOptions fields as a JSON object, for every fitted method")
    add_evaluate_arguments(e)
    e.add_argument("--no-record-command", dest="record_command", action="store_false",
                   help="leave the command line out of the JSON")
    common(e)
    e.set_defaults(func=_cmd_evaluate)
    from . import batch  # INPUT... --out-dir, --scheduler, --workers (imports no dask)

    batch.add_arguments(f, e)

    d = _add(sub, "demo", "train, fit simulated noisy joints of held-out motion, print and plot")
    d.add_argument("--data", default=None, help="folder of BVH clips (default: the built-in procedural gaits)")
    d.add_argument("--out", default="hgplvm-demo", help="output folder")
    d.add_argument("--frames", type=_int_at_least(2), default=300, help="training frames")
    d.add_argument("--iters", type=_int_at_least(0), default=80, help="L-BFGS iterations")
    d.add_argument("--latent-dims", type=_int_at_least(1, 64), default=3, help="q of every node")
    d.add_argument("--gaits", type=_int_at_least(1, 1000), default=12, help="procedural training clips")
    d.add_argument("--gait-seconds", type=_float_at_least(0.1, hi=600.0), default=2.0,
                   help="length of each procedural clip (s)")
    d.add_argument("--every", type=_int_at_least(1), default=None,
                   help="test on every k-th frame (default 3 for gaits, 20 for BVH)")
    d.add_argument("--seeds", type=_int_list, default=[0, 1, 2], help="noise seeds, comma-separated")
    d.add_argument("--methods", type=_name_list, default=["raw", "hgplvm", "hgplvm_root", "pca", "nn"],
                   help="methods, comma-separated")
    d.add_argument("--seed", type=int, default=0, help="random seed")
    common(d)
    d.set_defaults(func=_cmd_demo)

    import importlib

    for name, (module, func) in PLUGINS.items():
        if include is not None and name not in include:
            continue
        try:
            add = getattr(importlib.import_module(module), func, None)
        except ImportError:
            add = None
        if add is not None:
            add(sub)
    return parser


#: Output paths of plugin commands, checked (like the built-in commands') before any work:
#: (command, sub-command or None) -> ((output attribute, (input attributes...)), ...).
_PLUGIN_OUTPUTS: dict[tuple[str, str | None], tuple[tuple[str, tuple[str, ...]], ...]] = {
    ("sample", None): (("out", ("model", "joints")), ("summary", ("model", "joints", "out")),
                       ("save_model_error", ("model", "joints", "out")), ("hdf5", ("model", "joints", "out"))),
    ("frontend", "train"): (("out", ("data",)),),
    ("frontend", "predict"): (("output", ("checkpoint", "input")),),
    ("frontend", "render"): (("out", ("data",)),),
}


def _check_plugin_outputs(args: argparse.Namespace) -> None:
    key = (args.command, getattr(args, "frontend_command", None))
    for out, inputs in _PLUGIN_OUTPUTS.get(key, ()):
        paths: list[str] = []
        for name in inputs:
            v = getattr(args, name, None)
            paths += [] if v is None else [v] if isinstance(v, str) else list(v)
        _check_output(getattr(args, out, None), "--" + out.replace("_", "-"), inputs=paths)


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean bad input (a message for the user, exit 2), not a bug."""
    import zipfile

    return (ValueError, OSError, EOFError, zipfile.BadZipFile, MemoryError, OverflowError, ImportError)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 2000 else text[:2000] + " ..."


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hgplvm`` command line; returns the exit status (0 ok, 1 unexpected error, 2 bad input,
    130 interrupted)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False)) or os.environ.get("HGPLVM_DEBUG", "") not in ("", "0")
    name = f"hgplvm {args.command}"
    try:
        fn = getattr(args, "func", None) or getattr(args, "frontend_func", None)
        if fn is None:
            parser.print_help()
            return 2
        _check_plugin_outputs(args)
        return int(fn(args))
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except _user_errors() as err:
        if debug:
            import traceback

            traceback.print_exc()
        print(f"{name}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except Exception as err:
        if debug:
            raise
        print(f"{name}: error: unexpected {type(err).__name__}: {_one_line(err)} (a bug or an unchecked input; "
              "--debug shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
