"""``hgplvm demo``: train on the procedural gaits (or ``--data DIR``), fit simulated noisy joints of held-out
motion, print the metric table, write the figures and a BVH."""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._args import (
    CLIError,
    add_command,
    add_common,
    check_output,
    float_at_least,
    int_at_least,
    int_list,
    name_list,
    set_threads,
)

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


#: the procedural gaits' defaults (without --data)
GAITS, GAIT_SECONDS = 12, 2.0


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..dog import procedural_motions, read_motions, train_dog_model
    from ..evaluate import default_methods, evaluate, format_table, subsample_clips, write_json
    from ..fitting import fit_to_joints
    from ..plots import latent_space_figure, pose_figure, save_figure
    from ..simulate import point_parts, simulate_network

    # one thread unless asked: small exact GPs gain nothing from more, and on a busy machine torch's spinning
    # threads made the demo many times slower
    check_output(args.out, "--out", inputs=[args.data] if args.data else [], folder=True)
    from ..evaluate import METHODS

    bad = [m for m in args.methods if m not in METHODS]
    if bad:  # before the training, not after it
        raise CLIError(f"--methods: unknown method(s) {bad}; known: {', '.join(METHODS)}")
    if args.data and (args.gaits != GAITS or args.gait_seconds != GAIT_SECONDS):
        raise CLIError("--gaits / --gait-seconds are the procedural gaits' options: not read with --data")
    set_threads(args.threads or 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.data:
        motions = read_motions(args.data, progress=args.progress)
        if len(motions) < 2:
            raise ValueError("--data needs at least two BVH clips (one is held out for testing)")
        test = motions[4::5] if len(motions) >= 5 else motions[-1:]
        train = [m for m in motions if all(m is not t for t in test)]
        every = args.every or 20
        source = f"BVH clips in {args.data}: {len(train)} for training, {len(test)} held out"
    else:
        print("generating procedural gaits (walk, trot, canter) ...")
        train = procedural_motions(args.gaits, duration=args.gait_seconds, seed=args.seed, progress=args.progress)
        test = demo_held_out_motions(duration=args.gait_seconds, seed=args.seed + 1000)
        every = args.every or 3
        source = (f"procedural gaits: {len(train)} clips for training; held out: {len(test)} clips of gaits in "
                  "another gait's style (head, tail, spine, paw lift, body bob; " + ", ".join(m.name for m in test)
                  + ")")
    print(source)
    print(f"training the 9-node dog H-GPLVM on {args.frames} frames ({args.iters} L-BFGS iterations) ...")
    model = train_dog_model(train, num_frames=args.frames, max_iter=args.iters, latent_dims=args.latent_dims,
                            seed=args.seed, model_options={"lengthscale_floor": 0.3}, progress=args.progress)
    model.save(out / "dog_model.safetensors")
    print(f"trained in {model.info['train_seconds']:.1f} s; saved {out / 'dog_model.safetensors'}")
    methods = default_methods(model, args.methods, baseline_iter=args.iters, progress=args.progress)
    res = evaluate(methods, test, every=every, seeds=args.seeds, progress=args.progress)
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


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``hgplvm demo`` to the subparsers ``sub``."""
    d = add_command(sub, "demo", "train, fit simulated noisy joints of held-out motion, print and plot")
    d.add_argument("--data", default=None, help="folder of BVH clips (default: the built-in procedural gaits)")
    d.add_argument("--out", default="hgplvm-demo", help="output folder")
    d.add_argument("--frames", type=int_at_least(2), default=300, help="training frames")
    d.add_argument("--iters", type=int_at_least(0), default=80, help="L-BFGS iterations")
    d.add_argument("--latent-dims", type=int_at_least(1, 64), default=3, help="q of every node")
    d.add_argument("--gaits", type=int_at_least(1, 1000), default=GAITS, help="procedural training clips")
    d.add_argument("--gait-seconds", type=float_at_least(0.1, hi=600.0), default=GAIT_SECONDS,
                   help="length of each procedural clip (s)")
    d.add_argument("--every", type=int_at_least(1), default=None,
                   help="test on every k-th frame (default 3 for gaits, 20 for BVH)")
    d.add_argument("--seeds", type=int_list, default=[0, 1, 2], help="noise seeds, comma-separated")
    d.add_argument("--methods", type=name_list, default=["raw", "hgplvm", "hgplvm_root", "pca", "nn"],
                   help="methods, comma-separated")
    d.add_argument("--seed", type=int, default=0, help="random seed")
    add_common(d)
    d.set_defaults(func=run)
    return d
