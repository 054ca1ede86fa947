"""The evaluation harness of docs/evaluation.md: simulated network output on held-out clips, every method
through the same fitting code, metrics in millimetres, mean and spread over clips and seeds.

Protocol
--------
- Ground truth: forward kinematics of every ``every``-th frame of each test clip, all joints plus end
  sites (27 points for MANN), metres.
- Per seed and clip, :func:`estimators.simulate.simulate_network` (its own seeded stream per (seed, clip)).
- Methods (:func:`default_methods`): ``raw`` (the simulated joints; visible joints only), ``hgplvm`` (the
  dog tree, every node's latent free: the default fit), ``hgplvm_root`` (root latent only), ``flat`` /
  ``flat_total`` (one-node GPLVM with the root's / the tree's total latent dimension, trained on the same
  frames), ``pca`` (PCA prior), ``nn`` (nearest training pose after rigid alignment).
  All frames of all clips of one seed are fitted in one batched call per method. The same protocol, one unit
  of work per (clip, seed) (:func:`evaluate_clip`, then :func:`assemble`), is what
  :func:`estimators.batch.evaluate_many` maps over a Dask cluster; there each method fits one clip at a time.
- Metrics per clip (:func:`estimators.metrics.score_frames`), then for each seed the mean over clips, then
  the mean over seeds. Spread: the standard deviation over seeds (of the clip means) and over clips (of
  the seed means). ``fps``: frames fitted per second of wall-clock time (all frames of a seed at once),
  after an untimed warm-up fit per model (its first fit decodes the training poses of the start pool and
  the tree prior's variances at the training latents once per model).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from skeleton import Motion

from ._files import atomic_write
from .dog import DogModel, read_motions
from .fitting import fit_to_joints
from .metrics import format_metric_rows, score_frames
from .simulate import NOISE_PRESETS, NoiseModel, point_parts, simulate_network

__all__ = ["METHODS", "Method", "evaluate", "evaluate_clip", "assemble", "prepare", "warm_up", "default_methods", "format_table",
           "write_json", "METRICS", "subsample_clips"]

#: Scalar metrics reported per method (mm; PCK as fractions; fps in frames/s).
METRICS = ("mpjpe", "mpjpe_visible", "mpjpe_occluded", "pa_mpjpe", "pck50", "pck100", "bone_error", "fps")


@dataclass
class Method:
    """One method of the harness: a model (None for ``raw``) and its fit options."""

    name: str
    model: DogModel | None
    options: dict[str, Any] = field(default_factory=dict)
    description: str = ""


#: Every method :func:`default_methods` builds (its default ``names`` are the first seven).
METHODS = ("raw", "hgplvm", "hgplvm_root", "flat", "flat_total", "pca", "nn", "encoder", "encoder_refine",
           "encoder_fast")


def subsample_clips(clips: Sequence[Motion], every: int = 20) -> list[Motion]:
    """Every ``every``-th frame of each clip (the evaluation frames of the protocol)."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    return [m.subsample(every) for m in clips]


def test_frames(clips: Sequence[Motion], every: int = 20) -> list[Motion]:
    """Deprecated name of :func:`subsample_clips` (a library function, not a test)."""
    warnings.warn("estimators.evaluate.test_frames is deprecated: use subsample_clips", DeprecationWarning,
                  stacklevel=2)
    return subsample_clips(clips, every)


test_frames.__test__ = False  # type: ignore[attr-defined]  # not a pytest test


def default_methods(model: DogModel, names: Sequence[str] = METHODS[:7],
                    *, flat: DogModel | None = None, flat_total: DogModel | None = None, pca_dim: int | None = None,
                    nn_library: DogModel | None = None, fit_options: Mapping[str, Any] | None = None,
                    baseline_iter: int = 300, baseline_dir: str | os.PathLike[str] | None = None,
                    progress: bool = False) -> list[Method]:
    """The protocol's methods for a trained dog model.

    Flat models not given are trained on ``model``'s own training frames (``baseline_iter`` L-BFGS steps)
    and, with ``baseline_dir``, saved there (and reused when a file of the same name exists).
    """
    from .baselines import flat_model, pca_model, pose_library

    fo = dict(fit_options or {})
    prior = model.prior
    q_root = prior.nodes[prior.spec.roots[0]].latent_dim if model.kind in ("hgplvm", "flat") else 3
    q_total = sum(n.latent_dim for n in prior.nodes.values()) if model.kind in ("hgplvm", "flat") else 10
    out: list[Method] = []

    def flat_for(q: int, given: DogModel | None) -> DogModel:
        if given is not None:
            return given
        path = Path(baseline_dir) / f"flat_q{q}_n{int(prior.num_frames)}.safetensors" if baseline_dir else None
        if path is not None and path.is_file():
            return DogModel.load(path)
        m = flat_model(model, q, max_iter=baseline_iter, progress=progress)
        if path is not None:
            m.save(path)
        return m

    for name in names:
        if name == "raw":
            out.append(Method("raw", None, {}, "the simulated joints (visible only)"))
        elif name == "hgplvm":
            out.append(Method("hgplvm", model, {**fo, "free": "all"}, "H-GPLVM, every node's latent free"))
        elif name == "hgplvm_root":
            out.append(Method("hgplvm_root", model, {**fo, "free": "root"}, "H-GPLVM, root latent only"))
        elif name == "flat":
            out.append(Method("flat", flat_for(q_root, flat), {**fo, "free": "root"},
                              f"flat GPLVM, q = {q_root} (the root's)"))
        elif name == "flat_total":
            out.append(Method("flat_total", flat_for(q_total, flat_total), {**fo, "free": "root"},
                              f"flat GPLVM, q = {q_total} (the tree's total)"))
        elif name == "pca":
            k = int(pca_dim) if pca_dim is not None else q_total
            out.append(Method("pca", pca_model(model, k), {**fo, "free": "root"}, f"PCA prior, {k} components"))
        elif name == "nn":
            lib = nn_library if nn_library is not None else pose_library(model)
            out.append(Method("nn", lib, {**fo, "free": "none"},
                              f"nearest of {lib.prior.num_frames} training poses, rigid alignment"))
        elif name in ("encoder", "encoder_refine", "encoder_fast"):
            out.append(_encoder_method(name, model, fo))
        else:
            raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return out


def _encoder_method(name: str, model: DogModel, fo: dict[str, Any]) -> Method:
    """The per-frame protocol's methods from the model's dog encoder: alone, refined, the fast setting."""
    from .dog_encoder import FAST_OPTIONS, REFINE_ITERATIONS, dog_encoder

    if dog_encoder(model) is None:
        raise ValueError(f"method {name!r} needs a model file with a dog encoder (hgplvm train-encoder)")
    if name == "encoder_fast":
        return Method(name, model, {**FAST_OPTIONS, **fo}, "the fast setting: the encoder's first network alone, "
                      "no reported objective (FAST_OPTIONS)")
    k = 0 if name == "encoder" else REFINE_ITERATIONS
    return Method(name, model, {**fo, "init": "encoder", "refine": k}, "the dog encoder alone" if k == 0 else
                  f"the dog encoder's start, {k} iterations beside the multi-start's best starts")


def _seed(seed: int, clip: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(clip)]))


def evaluate(
    methods: Sequence[Method],
    clips: Sequence[Motion] | str | os.PathLike[str],
    *,
    every: int = 20,
    seeds: Sequence[int] = (0, 1, 2),
    noise: NoiseModel | str = "default",
    progress: bool = False,
) -> dict[str, Any]:
    """Run the protocol; returns the JSON-able results (see the module docstring).

    Parameters
    ----------
    methods
        From :func:`default_methods` (or hand-made).
    clips
        Test motions, or a folder / file of BVH clips.
    every
        Test on every ``every``-th frame.
    seeds
        Seeds of the simulation.
    noise
        A :class:`NoiseModel` or a name in :data:`estimators.simulate.NOISE_PRESETS`.
    """
    clips, noise_name, noise, frames, pp = prepare(methods, clips, every, noise, progress=progress)
    truths = [m.positions(include_end_sites=True) for m in frames]
    lengths = [t.shape[0] for t in truths]
    warm_up(methods, np.concatenate(truths)[:2])
    # per method, per seed, per clip metrics
    per: dict[str, list[list[dict[str, Any]]]] = {m.name: [] for m in methods}
    fps: dict[str, list[float]] = {m.name: [] for m in methods}
    flagged: dict[str, int] = {m.name: 0 for m in methods}
    occluded_frames: list[int] = []
    total = len(seeds) * len(methods)
    bar = tqdm(total=total, desc="evaluate", disable=not progress)
    for s in seeds:
        sims = [simulate_network(t, pp, noise, seed=_seed(s, i)) for i, t in enumerate(truths)]
        X = np.concatenate([x.joints for x in sims])
        C = np.concatenate([x.confidence for x in sims])
        G = np.concatenate([x.truth for x in sims])
        O = np.concatenate([x.occluded for x in sims])
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        occluded_frames.append(int(O.any(1).sum()))
        for meth in methods:
            bar.set_postfix(seed=s, method=meth.name)
            if meth.model is None:
                pred, valid, secs = X, ~O, math.nan
            else:
                t0 = time.perf_counter()
                res = fit_to_joints(meth.model, X, C, **meth.options)
                secs = time.perf_counter() - t0
                pred, valid = res.joints, None
                flagged[meth.name] += int(res.flagged.sum())
            scores = []
            for i in range(len(frames)):
                a, b = bounds[i], bounds[i + 1]
                scores.append(score_frames(pred[a:b], G[a:b], visible=~O[a:b], occluded=O[a:b], parts=pp,
                                           skeleton=frames[i].skeleton,
                                           pred_valid=None if valid is None else valid[a:b]))
            per[meth.name].append(scores)
            fps[meth.name].append(X.shape[0] / secs if secs == secs else math.nan)
            bar.update(1)
    bar.close()
    return _assemble(methods, clips, every, seeds, noise_name, noise, lengths, int(truths[0].shape[1]), per, fps,
                     flagged, occluded_frames)


def prepare(methods: Sequence[Method], clips: Sequence[Motion] | str | os.PathLike[str], every: int,
            noise: NoiseModel | str, *, progress: bool = False
            ) -> tuple[list[Motion], str, NoiseModel, list[Motion], np.ndarray]:
    """Check the protocol's inputs; returns ``(clips, noise_name, noise, frames, parts)`` (``parts``: the
    ``(P,)`` part of every point, :func:`estimators.simulate.point_parts`)."""
    if isinstance(clips, (str, os.PathLike)):
        clips = read_motions(clips, progress=progress)
    if not clips:
        raise ValueError("no test clips")
    if isinstance(noise, str):
        if noise not in NOISE_PRESETS:
            raise ValueError(f"unknown noise setting {noise!r}; choose from {list(NOISE_PRESETS)}")
        noise_name, noise = noise, NOISE_PRESETS[noise]
    else:
        noise_name = "custom"
    ref = next((m.model for m in methods if m.model is not None), None)
    if ref is None:
        raise ValueError("at least one method needs a model (for the skeleton and its parts)")
    sk = ref.skeleton
    for c in clips:
        if not c.skeleton.same_topology(sk):
            raise ValueError(f"clip {c.name!r} is not of the model's skeleton")
    pp = point_parts(ref.layout.parts, sk.names, sk.end_site_parents)
    return list(clips), noise_name, noise, subsample_clips(clips, every), pp


def warm_up(methods: Sequence[Method], joints: np.ndarray) -> None:
    """An untimed fit of a few frames ``joints`` (n, P, 3) per model: a model's first fit decodes its training
    poses (the start pool) and the tree prior's variances at the training latents once; later fits reuse them."""
    for meth in methods:
        if meth.model is not None:
            fit_to_joints(meth.model, joints, **{**meth.options, "fine_iter": 1})


def evaluate_clip(methods: Sequence[Method], frames: Motion, clip: int, seed: int, noise: NoiseModel,
                  parts: np.ndarray) -> dict[str, Any]:
    """The protocol's unit of work: one test clip (its test frames ``frames``, index ``clip``) and one seed.

    The simulation draws from the same stream as :func:`evaluate` (seeded by (seed, clip)); each method fits
    this clip's frames alone. Returns ``{"seed", "clip", "frames", "occluded_frames", "methods": {name:
    {"scores": score_frames(...), "seconds", "flagged"}}}``; :func:`assemble` turns a full set into
    :func:`evaluate`'s results. Maps over clips and seeds (:func:`estimators.batch.evaluate_many`).
    """
    truth = frames.positions(include_end_sites=True)
    sim = simulate_network(truth, parts, noise, seed=_seed(seed, clip))
    out: dict[str, Any] = {"seed": int(seed), "clip": int(clip), "frames": int(truth.shape[0]),
                           "points": int(truth.shape[1]), "occluded_frames": int(sim.occluded.any(1).sum()), "methods": {}}
    for meth in methods:
        if meth.model is None:
            pred, valid, secs, flagged = sim.joints, ~sim.occluded, math.nan, 0
        else:
            t0 = time.perf_counter()
            res = fit_to_joints(meth.model, sim.joints, sim.confidence, **meth.options)
            secs = time.perf_counter() - t0
            pred, valid, flagged = res.joints, None, int(res.flagged.sum())
        scores = score_frames(pred, sim.truth, visible=~sim.occluded, occluded=sim.occluded, parts=parts,
                              skeleton=frames.skeleton, pred_valid=valid)
        out["methods"][meth.name] = {"scores": scores, "seconds": secs, "flagged": flagged}
    return out


def assemble(methods: Sequence[Method], clips: Sequence[Motion], units: Sequence[Mapping[str, Any]], *,
             every: int, seeds: Sequence[int], noise_name: str, noise: NoiseModel) -> dict[str, Any]:
    """:func:`evaluate`'s results from one :func:`evaluate_clip` unit per (clip, seed), in any order.

    ``fps`` of a seed: its frames over the summed fitting seconds of its clips.
    """
    by = {(int(u["seed"]), int(u["clip"])): u for u in units}
    missing = [(s, i) for s in seeds for i in range(len(clips)) if (int(s), i) not in by]
    if missing:
        raise ValueError(f"no result for (seed, clip) {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    lengths = [int(by[(int(seeds[0]), i)]["frames"]) for i in range(len(clips))]
    per: dict[str, list[list[dict[str, Any]]]] = {m.name: [] for m in methods}
    fps: dict[str, list[float]] = {m.name: [] for m in methods}
    flagged: dict[str, int] = {m.name: 0 for m in methods}
    occluded_frames: list[int] = []
    for s in seeds:
        row = [by[(int(s), i)] for i in range(len(clips))]
        occluded_frames.append(sum(int(u["occluded_frames"]) for u in row))
        for meth in methods:
            r = [u["methods"][meth.name] for u in row]
            per[meth.name].append([x["scores"] for x in r])
            secs = sum(float(x["seconds"]) for x in r)
            fps[meth.name].append(sum(lengths) / secs if secs == secs else math.nan)
            flagged[meth.name] += sum(int(x["flagged"]) for x in r)
    points = int(by[(int(seeds[0]), 0)]["points"])
    return _assemble(methods, clips, every, seeds, noise_name, noise, lengths, points, per, fps, flagged,
                     occluded_frames)


def _assemble(methods: Sequence[Method], clips: Sequence[Motion], every: int, seeds: Sequence[int],
              noise_name: str, noise: NoiseModel, lengths: Sequence[int], points: int,
              per: Mapping[str, list[list[dict[str, Any]]]], fps: Mapping[str, list[float]],
              flagged: Mapping[str, int], occluded_frames: Sequence[int]) -> dict[str, Any]:
    out_methods: dict[str, Any] = {}
    for meth in methods:
        out_methods[meth.name] = _aggregate(per[meth.name], fps[meth.name])
        out_methods[meth.name]["description"] = meth.description
        out_methods[meth.name]["options"] = {k: (v if isinstance(v, (int, float, str, bool, type(None), list, tuple))
                                                 else repr(v)) for k, v in meth.options.items()}
        out_methods[meth.name]["flagged_frames"] = flagged[meth.name]
        if meth.model is not None:
            out_methods[meth.name]["model"] = _model_info(meth.model)
    return {
        "protocol": {
            "clips": [c.name for c in clips], "every": every, "frames": int(sum(lengths)),
            "points_per_frame": int(points), "seeds": [int(s) for s in seeds],
            "noise": noise_name, "noise_parameters": noise.to_dict(),
            "occluded_frames_per_seed": list(occluded_frames),
        },
        "methods": out_methods,
        "machine": {"platform": platform.platform(), "processor": platform.machine(), "cpus": os.cpu_count(),
                    "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
    }


def _model_info(m: DogModel) -> dict[str, Any]:
    info: dict[str, Any] = {"kind": m.kind, "num_frames": int(m.prior.num_frames)}
    if m.kind in ("hgplvm", "flat"):
        info["latent_dims"] = {k: int(n.latent_dim) for k, n in m.prior.nodes.items()}
    for k in ("train_seconds", "iterations", "status", "num_components"):
        if k in m.info:
            info[k] = m.info[k]
    return info


def _aggregate(per_seed: list[list[dict[str, Any]]], fps: list[float]) -> dict[str, Any]:
    """Mean over clips per seed, then mean and spread over seeds (and the spread over clips)."""
    with warnings.catch_warnings():  # a clip or seed without a figure (no occluded point) is NaN, skipped
        warnings.simplefilter("ignore", RuntimeWarning)
        return _aggregate_nan(per_seed, fps)


def _aggregate_nan(per_seed: list[list[dict[str, Any]]], fps: list[float]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    spread: dict[str, Any] = {}

    def table(get) -> np.ndarray:  # (seeds, clips), NaN where undefined
        return np.array([[np.nan if get(c) is None else float(get(c)) for c in seed] for seed in per_seed])

    def summarise(name: str, A: np.ndarray) -> None:
        if np.isnan(A).all():
            out[name] = None
            return
        seed_means = np.nanmean(A, axis=1)
        clip_means = np.nanmean(A, axis=0)
        out[name] = float(np.nanmean(seed_means))
        spread[name] = {"std_seeds": float(np.nanstd(seed_means)), "std_clips": float(np.nanstd(clip_means)),
                        "per_seed": [float(v) for v in seed_means]}

    for k in METRICS[:-1]:
        summarise(k, table(lambda c, k=k: c[k]))
    f = np.array(fps, dtype=np.float64)
    out["fps"] = None if np.isnan(f).all() else float(np.nanmean(f))
    if out["fps"] is not None:
        spread["fps"] = {"std_seeds": float(np.nanstd(f)), "per_seed": [float(v) for v in f]}
    parts = list(per_seed[0][0]["parts"])
    out["parts"] = {}
    spread["parts"] = {}
    for p in parts:
        A = table(lambda c, p=p: c["parts"].get(p))
        if np.isnan(A).all():
            out["parts"][p] = None
            continue
        seed_means = np.nanmean(A, axis=1)
        out["parts"][p] = float(np.nanmean(seed_means))
        spread["parts"][p] = {"std_seeds": float(np.nanstd(seed_means)),
                              "std_clips": float(np.nanstd(np.nanmean(A, axis=0)))}
    out["spread"] = spread
    return out


def format_table(results: Mapping[str, Any], *, parts: bool = True) -> str:
    """A printable table of the main metrics (mean +- std over seeds); with ``parts`` also MPJPE by body part
    and the spread over clips."""
    cols = [("mpjpe", "all"), ("mpjpe_visible", "visible"), ("mpjpe_occluded", "occluded"), ("pa_mpjpe", "PA"),
            ("pck50", "PCK50"), ("pck100", "PCK100"), ("bone_error", "bone"), ("fps", "fps")]
    lines = format_metric_rows(results["methods"], cols, name_width=13, width=15)
    p = results["protocol"]
    lines.append(f"({p['frames']} frames of {len(p['clips'])} clips, every {p['every']}-th frame, {p['points_per_frame']} "
                 f"points, seeds {p['seeds']}, noise {p['noise']}; mm, PCK in %, mean +- std over seeds; "
                 "simulated network output on motion capture)")
    if not parts:
        return "\n".join(lines)
    first: Mapping[str, Any] = next(iter(results["methods"].values()), {})
    names = list(first.get("parts", {}))
    short = {n: n.replace("front_", "f").replace("back_", "b").replace("_leg", "").replace("left", "L")
             .replace("right", "R") for n in names}
    lines.append("")
    head = f"{'MPJPE by part':<13}" + "".join(f"{short[n]:>8}" for n in names) + f"{'| std over clips: all':>23}"
    head += f"{'visible':>9}{'occluded':>10}"
    lines += [head, "-" * len(head)]
    for name, m in results["methods"].items():
        row = f"{name:<13}"
        for n in names:
            v = m.get("parts", {}).get(n)
            row += f"{'-':>8}" if v is None else f"{v:>8.1f}"
        row += f"{'|':>3}"
        for k, w in (("mpjpe", 20), ("mpjpe_visible", 9), ("mpjpe_occluded", 10)):
            sd = m.get("spread", {}).get(k, {}).get("std_clips")
            row += f"{'-':>{w}}" if sd is None or m.get(k) is None else f"{sd:>{w}.1f}"
        lines.append(row)
    lines.append("(per part: all points of the part, visible or not, mean over clips and seeds; fL = front_left_leg, "
                 "bR = back_right_leg, ...; std over clips: of the seed-averaged clip means)")
    return "\n".join(lines)


def _json_value(o: Any) -> Any:
    """What :func:`json.dump` cannot write itself: numpy and torch numbers and arrays as numbers and lists,
    paths as strings, dataclasses as their fields; anything else (an option object such as a prior) as its
    ``repr``, so that a finished evaluation is never lost to an option JSON cannot hold."""
    if isinstance(o, (np.generic, np.ndarray)):
        return o.tolist()
    if isinstance(o, torch.Tensor):
        return o.detach().cpu().tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    return repr(o)


def write_json(results: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Write results as JSON atomically (see :func:`_json_value` for values JSON has no type for)."""
    with atomic_write(path) as tmp, open(tmp, "w") as fh:
        json.dump(results, fh, indent=2, default=_json_value)
        fh.write("\n")
