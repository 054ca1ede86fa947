"""The ``hgplvm`` command line, thin over the library.

- ``hgplvm train [BVH files or folders] --out MODEL``: train a motion prior (the dog tree, a flat GPLVM or a
  JSON spec) on BVH clips, or on the built-in procedural gaits when no data is given;
- ``hgplvm fit --model MODEL --joints FILE --out FIT.npz [--bvh FIT.bvh]``: fit a model to 3D joints
  (``.npz`` with ``joints`` (T, P, 3) and optional ``confidence`` (T, P), or a ``.npy`` array);
  ``hgplvm fit --model MODEL INPUT... --out-dir DIR [--scheduler serial|local|ADDRESS] [--workers N]``:
  many clips, one task per clip, on Dask (:mod:`estimators.batch`);
- ``hgplvm evaluate --model MODEL --clips DIR --json OUT [--scheduler ...]``: the evaluation protocol
  (docs/EVALUATION.md; with ``--scheduler`` one task per clip and seed);
- ``hgplvm demo``: train on the procedural gaits (or ``--data DIR``), fit simulated noisy joints of held-out
  motion, print the metric table, write a latent-space plot, a fitted-vs-true pose figure and a BVH;
- ``hgplvm frontend ...``: the keypoint frontend (when :mod:`estimators.frontend` is installed);
- ``hgplvm sample ...``: emcee posterior samples of fitted poses (:mod:`estimators.sample_cli`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "PLUGINS"]


def _threads(n: int | None) -> None:
    import torch

    if n is not None:
        if n < 1:
            raise ValueError(f"--threads must be >= 1, got {n}")
        torch.set_num_threads(n)


def _latent_dims(text: str) -> int | dict[str, int]:
    text = text.strip()
    if "=" not in text:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"--latent-dims must be an integer or name=q,...; got {text!r}") from None
    out: dict[str, int] = {}
    for item in text.split(","):
        name, _, q = item.partition("=")
        try:
            out[name.strip()] = int(q)
        except ValueError:
            raise ValueError(f"--latent-dims: bad entry {item!r} (use name=q)") from None
    return out


def _json_arg(text: str | None, what: str) -> dict[str, Any]:
    if not text:
        return {}
    p = Path(text)
    raw = p.read_text() if p.is_file() else text
    try:
        d = json.loads(raw)
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} is not valid JSON (or a JSON file): {e}") from None
    if not isinstance(d, dict):
        raise ValueError(f"{what} must be a JSON object")
    return d


def _training_motions(args: argparse.Namespace) -> list[Any]:
    from .dog import procedural_motions, read_motions

    if args.data:
        return read_motions(args.data, progress=args.progress)
    return procedural_motions(args.gaits, duration=args.gait_seconds, seed=args.seed, progress=args.progress)


# ---------------------------------------------------------------------------------------------- train
def _cmd_train(args: argparse.Namespace) -> int:
    from .dog import train_dog_model

    _threads(args.threads)
    motions = _training_motions(args)
    tree: Any = args.tree
    if tree not in ("dog", "flat"):
        tree = _json_arg(tree, "--tree")
    dims = _latent_dims(args.latent_dims)
    options = _json_arg(args.options, "--options")
    if args.lengthscale_floor:
        options.setdefault("lengthscale_floor", args.lengthscale_floor)
    t0 = time.perf_counter()
    dm = train_dog_model(motions, tree=tree, latent_dims=dims, num_frames=args.frames, every=args.every,
                         max_iter=args.iters, model_options=options, seed=args.seed,
                         checkpoint=args.out if args.checkpoint_every else None,
                         checkpoint_every=args.checkpoint_every or 25, progress=args.progress)
    dm.info["source"] = [str(p) for p in args.data] if args.data else f"procedural gaits ({args.gaits} clips)"
    dm.save(args.out)
    print(dm.prior.summary() if hasattr(dm.prior, "summary") else dm.kind)
    print(f"trained on {dm.info['num_frames']} frames in {time.perf_counter() - t0:.1f} s "
          f"({dm.info['iterations']} iterations, {dm.info['status']}); saved {args.out}")
    return 0


# ---------------------------------------------------------------------------------------------- fit
def _read_joints(path: str) -> tuple[Any, Any]:
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"no joints file at {p}")
    if p.suffix == ".npy":
        return np.load(p, allow_pickle=False), None
    if p.suffix == ".npz":
        with np.load(p, allow_pickle=False) as f:
            if "joints" not in f:
                raise ValueError(f"{p}: an .npz of joints needs the array 'joints' (T, P, 3); it has {list(f.keys())}")
            conf = f["confidence"] if "confidence" in f else None
            return f["joints"], conf
    raise ValueError(f"{p}: joints must be an .npz (joints[, confidence]) or a .npy file")


def _cmd_fit(args: argparse.Namespace) -> int:
    from .dog import DogModel
    from .fitting import fit_to_joints

    _threads(args.threads)
    opts = _json_arg(args.options, "--options")
    for k in ("free", "rotation", "loss"):
        if getattr(args, k) is not None:
            opts[k] = getattr(args, k)
    if args.up is not None:
        try:
            opts["up"] = tuple(float(v) for v in args.up.split(","))
        except ValueError:
            raise ValueError(f"--up must be three numbers x,y,z, got {args.up!r}") from None
    if args.sequence:
        opts["sequence"] = True
    if args.smoothness:
        opts["smoothness"] = args.smoothness
        opts["sequence"] = True
    if args.estimate_shape:
        opts["estimate_shape"] = True
    if args.inputs or args.out_dir or args.scheduler:  # many clips (estimators.batch)
        from .batch import fit_command

        return fit_command(args, opts)
    if not (args.joints and args.out):
        raise ValueError("fit needs --joints FILE --out FIT.npz (one clip) or INPUT... --out-dir DIR (many)")
    model = DogModel.load(args.model)
    joints, conf = _read_joints(args.joints)
    res = fit_to_joints(model, joints, conf, progress=args.progress, **opts)
    res.save_npz(args.out)
    print(f"fitted {res.num_frames} frames in {res.seconds:.2f} s ({res.fps:.1f} frames/s); "
          f"{int(res.flagged.sum())} flagged; wrote {args.out}")
    if args.bvh:
        res.write_bvh(args.bvh, fps=args.fps)
        print(f"wrote {args.bvh} (camera space, {args.fps} fps)")
    return 0


# ---------------------------------------------------------------------------------------------- evaluate
def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .baselines import pose_library
    from .dog import DogModel, read_motions
    from .evaluate import default_methods, evaluate, format_table, write_json
    from .simulate import SETTINGS, NoiseModel

    _threads(args.threads)
    model = DogModel.load(args.model)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    noise: Any = args.noise
    if noise not in SETTINGS:
        noise = NoiseModel(**_json_arg(noise, "--noise"))
    nn_lib = None
    if args.nn_data:
        nn_lib = pose_library(model, read_motions(args.nn_data, progress=args.progress), every=args.nn_every)
    meths = default_methods(
        model, methods, flat=DogModel.load(args.flat_model) if args.flat_model else None,
        flat_total=DogModel.load(args.flat_total_model) if args.flat_total_model else None,
        pca_dim=args.pca_dim, nn_library=nn_lib, fit_options=_json_arg(args.fit_options, "--fit-options"),
        baseline_iter=args.baseline_iter, baseline_dir=args.baseline_dir, progress=args.progress,
    )
    if args.scheduler:  # one task per clip and seed (estimators.batch)
        from .batch import evaluate_many

        res = evaluate_many(meths, args.clips, scheduler=args.scheduler, workers=args.workers, every=args.every,
                            seeds=seeds, noise=noise, retries=args.retries, threads=args.threads or 1,
                            progress=args.progress)
    else:
        res = evaluate(meths, args.clips, every=args.every, seeds=seeds, noise=noise, progress=args.progress)
    res["command"] = "hgplvm " + " ".join(sys.argv[1:]) if args.record_command else None
    print(format_table(res))
    if args.json:
        write_json(res, args.json)
        print(f"wrote {args.json}")
    return 0


# ---------------------------------------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from .dog import procedural_motions, read_motions, train_dog_model
    from .evaluate import default_methods, evaluate, format_table, test_frames, write_json
    from .fitting import fit_to_joints
    from .plots import latent_space_figure, pose_figure, save_figure
    from .simulate import point_parts, simulate_network

    # one thread unless asked: small exact GPs gain nothing from more, and on a busy machine torch's spinning
    # threads made the demo 30x slower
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
        test = procedural_motions(3, duration=args.gait_seconds, seed=args.seed + 1000, progress=True)
        every = args.every or 3
        source = f"procedural gaits: {len(train)} clips for training, {len(test)} held-out clips (other seeds)"
    print(source)
    print(f"training the 9-node dog H-GPLVM on {args.frames} frames ({args.iters} L-BFGS iterations) ...")
    model = train_dog_model(train, num_frames=args.frames, max_iter=args.iters, latent_dims=args.latent_dims,
                            seed=args.seed, model_options={"lengthscale_floor": 0.3}, progress=True)
    model.save(out / "dog_model.safetensors")
    print(f"trained in {model.info['train_seconds']:.1f} s; saved {out / 'dog_model.safetensors'}")
    methods = default_methods(model, [m.strip() for m in args.methods.split(",")], baseline_iter=args.iters,
                              progress=True)
    res = evaluate(methods, test, every=every, seeds=[int(s) for s in args.seeds.split(",")], progress=True)
    res["source"] = source
    table = format_table(res)
    print(table)
    write_json(res, out / "results.json")
    (out / "results.txt").write_text(table + "\n")
    # figures of one held-out clip, seed 0
    clip = test_frames(test[:1], every)[0]
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(clip.positions(include_end_sites=True), pp, "default", seed=0)
    fit = fit_to_joints(model, sim.joints, sim.confidence)
    fit.write_bvh(out / "fitted.bvh", fps=clip.fps)
    np.savez(out / "fitted_vs_true.npz", fitted=fit.joints, truth=sim.truth, observed=sim.joints)
    root = model.prior.spec.roots[0]
    labels = model.prior.sequences.numpy() if hasattr(model.prior, "sequences") else None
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
PLUGINS = {
    "frontend": ("estimators.frontend.cli", "add_frontend_commands"),
    "sample": ("estimators.sample_cli", "add_sample_command"),
}


def build_parser(include: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``hgplvm`` parser; ``include`` names the plugin commands to add (default all that exist)."""
    parser = argparse.ArgumentParser(prog="hgplvm", description="Hierarchical GP-LVM motion priors for dogs: "
                                     "train, fit to 3D joints, evaluate, demo.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 is fastest on a busy machine)")
        p.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")

    t = sub.add_parser("train", help="train a motion prior on BVH clips or the procedural gaits")
    t.add_argument("data", nargs="*", help="BVH files or folders (none: the built-in procedural gaits)")
    t.add_argument("--out", required=True, help="model file to write (.safetensors)")
    t.add_argument("--tree", default="dog", help="'dog' (9 nodes), 'flat' (one node) or a JSON spec (file or text)")
    t.add_argument("--latent-dims", default="3", help="q of every node, or name=q,... (default 3)")
    t.add_argument("--iters", type=int, default=300, help="L-BFGS iterations (default 300)")
    t.add_argument("--frames", type=int, default=2000, help="training frames spread evenly over the clips")
    t.add_argument("--every", type=int, default=None, help="instead of --frames: every k-th frame of each clip")
    t.add_argument("--gaits", type=int, default=12, help="procedural clips when no data is given")
    t.add_argument("--gait-seconds", type=float, default=2.0)
    t.add_argument("--lengthscale-floor", type=float, default=0.3,
                   help="lower bound of every lengthscale (default 0.3, chosen on held-out training clips; "
                   "0 for none)")
    t.add_argument("--options", default=None, help="HGPLVM options as JSON")
    t.add_argument("--checkpoint-every", type=int, default=0, help="save to --out every k iterations")
    t.add_argument("--seed", type=int, default=0)
    common(t)
    t.set_defaults(func=_cmd_train)

    f = sub.add_parser("fit", help="fit a model to 3D joints (.npz joints[, confidence] or .npy)")
    f.add_argument("--model", required=True)
    f.add_argument("--joints", default=None, help="joints of one clip (.npz or .npy)")
    f.add_argument("--out", default=None, help="fitted result (.npz)")
    f.add_argument("--bvh", default=None, help="also write the fitted motion as BVH")
    f.add_argument("--fps", type=float, default=30.0, help="frame rate written to the BVH")
    f.add_argument("--free", choices=("all", "root", "none"), default=None)
    f.add_argument("--rotation", choices=("yaw", "full"), default=None,
                   help="'yaw' (default): about --up, for a level camera; 'full': any camera orientation")
    f.add_argument("--up", default=None, help="camera-space up axis as x,y,z (default 0,1,0; a camera with "
                   "image y pointing down and level: 0,-1,0)")
    f.add_argument("--loss", choices=("squared", "huber", "geman_mcclure"), default=None)
    f.add_argument("--sequence", action="store_true", help="frames are consecutive (neighbour starts)")
    f.add_argument("--smoothness", type=float, default=0.0, help="temporal smoothness weight (implies --sequence)")
    f.add_argument("--estimate-shape", action="store_true", help="estimate the skeleton with the shape model")
    f.add_argument("--options", default=None, help="FitOptions fields as JSON")
    common(f)
    f.set_defaults(func=_cmd_fit)

    e = sub.add_parser("evaluate", help="the evaluation protocol (simulated network output on test clips)")
    e.add_argument("--model", required=True)
    e.add_argument("--clips", required=True, help="folder of test BVH clips")
    e.add_argument("--every", type=int, default=20)
    e.add_argument("--seeds", default="0,1,2")
    e.add_argument("--methods", default="raw,hgplvm,hgplvm_root,flat,flat_total,pca,nn")
    e.add_argument("--noise", default="default", help="setting name (default, clean, heavy_tails, two_limbs, "
                   "tail_and_head) or NoiseModel fields as JSON")
    e.add_argument("--json", default=None, help="write the results here")
    e.add_argument("--flat-model", default=None, help="trained flat GPLVM with the root's latent dimension")
    e.add_argument("--flat-total-model", default=None, help="trained flat GPLVM with the tree's total dimension")
    e.add_argument("--baseline-dir", default=None, help="cache for flat models trained here")
    e.add_argument("--baseline-iter", type=int, default=300)
    e.add_argument("--pca-dim", type=int, default=None, help="PCA components (default: the tree's total q)")
    e.add_argument("--nn-data", default=None, help="BVH folder for the nearest-neighbour poses (default: the "
                   "model's training frames)")
    e.add_argument("--nn-every", type=int, default=5)
    e.add_argument("--fit-options", default=None, help="FitOptions fields as JSON, for every fitted method")
    e.add_argument("--no-record-command", dest="record_command", action="store_false")
    common(e)
    e.set_defaults(func=_cmd_evaluate)
    from . import batch  # INPUT... --out-dir, --scheduler, --workers (imports no dask)

    batch.add_arguments(f, e)

    d = sub.add_parser("demo", help="train, fit simulated noisy joints of held-out motion, print and plot")
    d.add_argument("--data", default=None, help="folder of BVH clips (default: the built-in procedural gaits)")
    d.add_argument("--out", default="hgplvm-demo", help="output folder")
    d.add_argument("--frames", type=int, default=300)
    d.add_argument("--iters", type=int, default=80)
    d.add_argument("--latent-dims", type=int, default=3)
    d.add_argument("--gaits", type=int, default=12)
    d.add_argument("--gait-seconds", type=float, default=2.0)
    d.add_argument("--every", type=int, default=None, help="test on every k-th frame (default 3 for gaits, 20 for BVH)")
    d.add_argument("--seeds", default="0,1,2")
    d.add_argument("--methods", default="raw,hgplvm,hgplvm_root,pca,nn")
    d.add_argument("--seed", type=int, default=0)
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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # plugin commands (and their imports) load only when asked for, or for the top-level help
    top = not argv or argv[0] in ("-h", "--help")
    parser = build_parser(None if top else [a for a in argv[:1] if a in PLUGINS])
    args = parser.parse_args(argv)
    try:
        if getattr(args, "func", None) is not None:
            return int(args.func(args))
        fn = getattr(args, "frontend_func", None)
        if fn is not None:
            return int(fn(args))
        parser.print_help()
        return 2
    except (ValueError, FileNotFoundError) as err:
        print(f"hgplvm {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
