"""Fitting throughput of the dog H-GPLVM on the protocol's test frames (frames per second, this CPU).

For a trained model (``--model``, e.g. the 9-node dog tree on ~2000 training frames) it simulates the
default network output (docs/evaluation.md, seed 0) on every 20th frame of the test clips, fits all frames
at once with each configuration ``--repeats`` times and prints the best and median frames/s, the time of
each stage (start selection, optimisation), the optimiser's row evaluations per frame and the accuracy of
that fit (MPJPE all / visible / occluded, mm), beside the model's own training time.

Configurations: ``default`` (FitOptions defaults: 4 starts, 4 hypotheses, 10 all-latent iterations, GP
products in float32), ``float64`` (the GP products in float64), ``single`` (1 hypothesis), ``fast``
(2 starts and hypotheses), ``root`` (root latent only), ``nn`` (nearest neighbour: the best training pose
after the robust rigid alignment); with a model file that has a dog encoder (``hgplvm train-encoder``):
``encoder`` (the encoder alone: its latents decoded and aligned in closed form), ``encoder_fast`` (the fast
setting, ``FAST_OPTIONS``: the first network alone, no reported objective), ``encK`` (then K
all-latent L-BFGS iterations, one start, one hypothesis), ``encKsP`` (the encoder's start and the
multi-start's P best starts, K iterations each, the 1 + P hypotheses combined); ``f32`` (poses, FK and
the optimiser in float32 as well); ``--configs`` picks, ``--option k=v`` adds
options to all. The model file's size and, with an encoder, the encoder's training time are printed.

Timings are wall-clock on a machine shared with other jobs: the load average before and after each run is
printed; run it when the machine is quiet for comparable figures. ``cpu fps``: frames per second of this
process's CPU time (best repeat), less sensitive to other jobs than wall time (with one thread it is what a
quiet core would give, up to shared caches). ``--profile``: then each config's fit under cProfile, the CPU
time of its parts (the encoder's MLP, the GP means, FK, ...). One torch thread by default (``--threads``).

Run: ``python bench/bench_fitting.py --model MODEL [--clips ../shared/data/mann-dog/test] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimators.dog import DogModel, read_motions  # noqa: E402
from estimators.dog_encoder import FAST_OPTIONS  # noqa: E402
from estimators.fitting import fit_to_joints  # noqa: E402
from estimators.metrics import score_frames  # noqa: E402
from estimators.simulate import point_parts, simulate_network  # noqa: E402

CONFIGS = {
    "default": {},
    "nn": {"free": "none"},
    "encoder": {"init": "encoder", "refine": 0},
    "encoder_fast": FAST_OPTIONS,
    "float64": {"gp_dtype": "float64"},
    "single": {"hypotheses": 1},
    "fast": {"starts": 2, "hypotheses": 2},
    "root": {"free": "root", "coarse_iter": 30, "hypotheses": 1},
    "f32": {"dtype": "float32"},
}


def config(name: str) -> dict:
    """The options of a configuration: a name of CONFIGS, ``encK`` (the encoder's start and K iterations) or
    ``encKsP`` (and the multi-start's P best starts, hypotheses combined: ``encoder_starts=P``)."""
    if name in CONFIGS:
        return CONFIGS[name]
    m = re.fullmatch(r"enc(\d+)(?:s(\d+))?", name)
    if m is None:
        raise SystemExit(f"unknown config {name!r}: one of {sorted(CONFIGS)}, encK or encKsP")
    return {"init": "encoder", "refine": int(m.group(1)), "encoder_starts": int(m.group(2) or 0)}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--clips", default=str(ROOT.parent / "shared" / "data" / "mann-dog" / "test"))
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--configs", default="default,float64,single,fast")
    ap.add_argument("--option", action="append", default=[], help="k=v fit option for every config")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--profile", action="store_true",
                    help="after the timings, the CPU time of each part of every config's fit (cProfile, repeats fits)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    extra = {}
    for kv in args.option:
        k, _, v = kv.partition("=")
        extra[k] = eval(v, {}, {})  # numbers, strings, tuples given by the user of the bench
    model = DogModel.load(args.model)
    sk = model.skeleton
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, python {platform.python_version()}, torch "
          f"{torch.__version__}, {torch.get_num_threads()} torch thread(s)")
    nodes = len(model.prior.nodes) if hasattr(model.prior, "nodes") else 0
    print(f"model: {args.model}: {model.kind}, {nodes} nodes, N = {model.prior.num_frames} training frames, "
          f"trained {model.info.get('iterations', '?')} L-BFGS iterations in "
          f"{model.info.get('train_seconds', float('nan')):.0f} s ({model.info.get('torch_threads', '?')} thread)")
    enc_info = model.info.get("encoder")
    size = Path(args.model).stat().st_size
    if enc_info is not None:
        from hgplvm.encoder import encoder_tensors

        enc_bytes = sum(v.numel() * v.element_size() for v in encoder_tensors(model.prior)[0].values())
        print(f"model file: {size / 1e6:.2f} MB with the dog encoder, {(size - enc_bytes) / 1e6:.2f} MB without "
              f"(its tensors: {enc_bytes / 1e6:.2f} MB); encoder trained in {enc_info.get('seconds', float('nan')):.0f} s "
              f"({enc_info.get('samples')} samples, hidden {enc_info.get('hidden')}, "
              f"{enc_info.get('torch_threads', '?')} thread)")
    else:
        print(f"model file: {size / 1e6:.2f} MB (no encoder)")
    clips = [m.subsample(args.every) for m in read_motions(args.clips)]
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    sims = [simulate_network(m.positions(include_end_sites=True), pp, "default",
                             seed=np.random.default_rng(np.random.SeedSequence([0, i])))
            for i, m in enumerate(clips)]
    X = np.concatenate([s.joints for s in sims])
    C = np.concatenate([s.confidence for s in sims])
    G = np.concatenate([s.truth for s in sims])
    O = np.concatenate([s.occluded for s in sims])
    print(f"test frames: {X.shape[0]} of {len(clips)} clips (every {args.every}th), {X.shape[1]} points, "
          f"{int(O.any(1).sum())} with a leg missing; seed 0, default noise")
    fit_to_joints(model, X[:4], C[:4], **extra)  # warm-up: pool poses, caches
    if enc_info is not None:
        fit_to_joints(model, X[:4], C[:4], init="encoder", refine=2, **extra)
    print(f"{'config':<9}{'best fps':>10}{'median':>9}{'cpu fps':>9}{'start s':>10}{'fit s':>8}{'evals/frame':>13}"
          f"{'all':>7}{'vis':>7}{'occ':>7}   load avg before/after")
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        opts = {**config(name), **extra}
        fps, cpu_fps, res = [], [], None
        load0 = os.getloadavg()[0]
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            res = fit_to_joints(model, X, C, **opts)
            fps.append(X.shape[0] / (time.perf_counter() - t0))
            cpu_fps.append(X.shape[0] / max(time.process_time() - c0, 1e-9))
        load1 = os.getloadavg()[0]
        assert res is not None
        sc = score_frames(res.joints, G, visible=~O, occluded=O, parts=pp, skeleton=sk)
        fit_s = sum(v for k, v in res.timings.items() if not k.endswith("_row_evals") and k not in ("starts", "encoder"))
        start_s = res.timings.get("starts", 0.0) + res.timings.get("encoder", 0.0)
        evals = sum(v for k, v in res.timings.items() if k.endswith("_row_evals"))
        print(f"{name:<9}{max(fps):>10.1f}{float(np.median(fps)):>9.1f}{max(cpu_fps):>9.1f}{start_s:>10.2f}"
              f"{fit_s:>8.2f}{evals:>13.1f}{sc['mpjpe']:>7.1f}{sc['mpjpe_visible']:>7.1f}"
              f"{sc['mpjpe_occluded']:>7.1f}   {load0:.1f} / {load1:.1f}", flush=True)
    if args.profile:
        for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
            profile(model, X, C, {**config(name), **extra}, name, args.repeats)


#: (what, file suffix, function) of the fit's parts that :func:`profile` reports (cumulative CPU time)
PARTS = [
    ("the whole fit (fit_to_joints)", "estimators/fitting.py", "fit_to_joints"),
    ("encoder MLP (LatentEncoder.forward_heads)", "hgplvm/encoder.py", "forward_heads"),
    ("canonicalisation (DogEncoder.canonicalise)", "estimators/dog_encoder.py", "canonicalise"),
    ("GP means of the tree (TreeDecoder.features)", "estimators/decoding.py", "features"),
    ("nearest training frame (the reference)", "estimators/decoding.py", "nearest_training"),
    ("objective (data term + prior)", "estimators/fit_problem.py", "objective"),
    ("closed-form re-alignment (Fitter._realign)", "estimators/fit_problem.py", "_realign"),
    ("forward kinematics (Body.points_of_pose)", "estimators/fit_problem.py", "points_of_pose"),
    ("decoders' construction (_stages)", "estimators/fitting.py", "_stages"),
    ("start search (Fitter.select_starts)", "estimators/fit_problem.py", "select_starts"),
    ("L-BFGS stages (Fitter.run_stage)", "estimators/fit_problem.py", "run_stage"),
    ("input weights (fitting_weights)", "estimators/weights.py", "fitting_weights"),
    ("the result (_result)", "estimators/fitting.py", "_result"),
]


def profile(model, X, C, opts: dict, name: str, repeats: int) -> None:
    """Print the CPU time (cProfile with the process clock; its overhead inflates Python-heavy parts) of
    each of :data:`PARTS` per fit of all frames, and its share of the whole fit."""
    import cProfile
    import pstats

    pr = cProfile.Profile(time.process_time)
    pr.enable()
    for _ in range(repeats):
        fit_to_joints(model, X, C, **opts)
    pr.disable()
    stats = pstats.Stats(pr).stats  # type: ignore[attr-defined]
    cum = {}
    for what, suffix, fn in PARTS:
        cum[what] = sum(v[3] for k, v in stats.items() if k[2] == fn and k[0].endswith(suffix)) / repeats
    total = cum[PARTS[0][0]]
    print(f"profile of {name} ({X.shape[0]} frames, {repeats} fits; CPU ms per fit, share of the fit):")
    for what, _, _ in PARTS:
        if cum[what] > 0:
            print(f"  {what:<46}{1000 * cum[what]:9.2f} ms {100 * cum[what] / max(total, 1e-12):6.1f} %")


if __name__ == "__main__":
    main()
