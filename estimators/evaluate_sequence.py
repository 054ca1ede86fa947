"""The sequence protocol (docs/sequence_protocol.md): consecutive frames in windows of a few seconds, with
occlusions that last. ``hgplvm evaluate --protocol sequence``.

Protocol
--------
- Test clips resampled to ``fps`` (30: every 2nd frame of the 60 fps MANN clips), cut into consecutive,
  non-overlapping windows of ``window_seconds``; at most ``windows_per_clip`` per clip, spread evenly.
  Ground truth: all joints plus end sites, metres.
- Per seed and window (own seeded stream): the per-frame protocol's rigid transform (one per window),
  noise and outliers per frame (:func:`estimators.simulate.simulate_network` with its occlusion off), then
  **occlusion as contiguous segments**: a leg (one of the four, at random) hidden for a duration uniform in
  ``[occlusion_min, occlusion_max]`` s, separated by visible gaps drawn so that about
  ``occlusion_fraction`` of the frames have a hidden leg (exponential gaps of mean
  ``mean_duration * (1 - fraction) / fraction``); optionally **whole-frame drop-outs**, segments of
  ``[dropout_min, dropout_max]`` s with nothing visible covering about ``dropout_fraction`` of the frames.
- Metrics per window (:func:`estimators.metrics.score_frames`: MPJPE all / visible / occluded, PA-MPJPE,
  PCK, bone error) plus the **acceleration error** (mm/frame^2): the mean over frames and points of
  ``|a_pred - a_true|`` with ``a_t = x_{t+1} - 2 x_t + x_{t-1}``. Mean over windows per seed, then mean
  and standard deviation over seeds. ``fps``: frames fitted per second, all windows of a seed one after
  the other (each window one clip fit), after an untimed warm-up fit per method.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from skeleton import Motion

from .dog import DogModel, read_motions
from .fitting import fit_to_joints
from .metrics import format_metric_rows, score_frames
from .simulate import LEGS, NOISE_PRESETS, point_parts, simulate_network

__all__ = ["SequenceProtocol", "sequence_windows", "simulate_sequence", "acceleration_error", "evaluate_sequence",
           "format_sequence_table", "sequence_methods", "SEQUENCE_METRICS", "run_cli"]

SEQUENCE_METRICS = ("mpjpe", "mpjpe_visible", "mpjpe_occluded", "pa_mpjpe", "pck50", "pck100", "accel_error")


@dataclass(frozen=True)
class SequenceProtocol:
    """Parameters of the sequence protocol (seconds, fractions; see the module docstring)."""

    fps: float = 30.0
    window_seconds: float = 4.0
    windows_per_clip: int | None = 2
    occlusion_min: float = 0.3
    occlusion_max: float = 1.5
    occlusion_fraction: float = 0.30
    dropout_min: float = 0.1
    dropout_max: float = 0.5
    dropout_fraction: float = 0.0
    noise: str = "default"

    def __post_init__(self) -> None:
        if not (self.fps > 0 and self.window_seconds > 0):
            raise ValueError("fps and window_seconds must be positive")
        if not 0 < self.occlusion_min <= self.occlusion_max or not 0 < self.dropout_min <= self.dropout_max:
            raise ValueError("segment durations need 0 < min <= max")
        for name in ("occlusion_fraction", "dropout_fraction"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.noise not in NOISE_PRESETS:
            raise ValueError(f"unknown noise setting {self.noise!r}; choose from {list(NOISE_PRESETS)}")


def sequence_windows(clips: Sequence[Motion], protocol: SequenceProtocol) -> list[Motion]:
    """Consecutive windows of ``window_seconds`` at ``fps`` (clips resampled by an integer step)."""
    out = []
    for c in clips:
        step = max(1, int(round(c.fps / protocol.fps)))
        if abs(c.fps / step - protocol.fps) > 1e-3 * protocol.fps:
            raise ValueError(f"clip {c.name!r} at {c.fps:g} fps cannot be resampled to {protocol.fps:g} fps by a step")
        m = c.subsample(step)
        n = int(round(protocol.window_seconds * protocol.fps))
        k = m.num_frames // n
        if k == 0:
            continue
        starts = np.arange(k) * n
        if protocol.windows_per_clip is not None and k > protocol.windows_per_clip:
            starts = starts[np.round(np.linspace(0, k - 1, protocol.windows_per_clip)).astype(int)]
        for s in starts:
            w = m.slice(int(s), int(s) + n)
            out.append(Motion(w.skeleton, w.rotations, w.root_translation, w.joint_translations, fps=w.fps,
                              name=f"{c.name}@{int(s)}"))
    if not out:
        raise ValueError(f"no clip is {protocol.window_seconds} s long")
    return out


def _segments(T: int, fps: float, lo: float, hi: float, fraction: float, rng: np.random.Generator
              ) -> list[tuple[int, int]]:
    """Contiguous [start, stop) segments covering about ``fraction`` of T frames."""
    if fraction <= 0:
        return []
    mean_len = 0.5 * (lo + hi)
    gap_mean = mean_len * (1 - fraction) / fraction
    out: list[tuple[int, int]] = []
    t = rng.exponential(gap_mean) * rng.random()  # the window starts inside a gap
    while True:
        start = int(round(t * fps))
        if start >= T:
            return out
        d = rng.uniform(lo, hi)
        stop = min(T, start + max(1, int(round(d * fps))))
        out.append((start, stop))
        t = stop / fps + rng.exponential(gap_mean)


def simulate_sequence(truth: Any, parts_of_points: Sequence[str] | np.ndarray, protocol: SequenceProtocol,
                      seed: int | np.random.Generator | None = 0):
    """One window's simulated network output (a :class:`~estimators.simulate.SimulatedJoints`), with
    contiguous leg occlusions and optional whole-frame drop-outs; ``info["segments"]`` lists them as
    (part or "all", start, stop)."""
    from dataclasses import replace

    rng = np.random.default_rng(seed)
    base = replace(NOISE_PRESETS[protocol.noise], occlusion_rate=0.0)
    sim = simulate_network(truth, parts_of_points, base, seed=rng)
    T = sim.joints.shape[0]
    pp = np.asarray(parts_of_points, dtype=object)
    occ = np.zeros(sim.occluded.shape, dtype=bool)
    segs: list[tuple[str, int, int]] = []
    for a, b in _segments(T, protocol.fps, protocol.occlusion_min, protocol.occlusion_max,
                          protocol.occlusion_fraction, rng):
        leg = LEGS[int(rng.integers(len(LEGS)))]
        occ[a:b] |= pp == leg
        segs.append((leg, a, b))
    for a, b in _segments(T, protocol.fps, protocol.dropout_min, protocol.dropout_max, protocol.dropout_fraction, rng):
        occ[a:b] = True
        segs.append(("all", a, b))
    X = sim.joints.copy()
    X[occ] = np.nan
    info = {**sim.info, "segments": segs}
    return type(sim)(X, np.where(occ, 0.0, 1.0), sim.truth, occ, sim.outlier & ~occ, sim.rotation,
                     sim.translation, info)


def acceleration_error(pred: Any, truth: Any) -> float:
    """Mean ``|a_pred - a_true|`` (mm / frame^2) over frames and points, ``a`` the second difference."""
    p, g = np.asarray(pred, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 3:
        raise ValueError(f"pred and truth must be (T, P, 3) of one shape, got {p.shape}, {g.shape}")
    if p.shape[0] < 3:
        return float("nan")
    ap = p[2:] - 2 * p[1:-1] + p[:-2]
    ag = g[2:] - 2 * g[1:-1] + g[:-2]
    return float(1000.0 * np.linalg.norm(ap - ag, axis=-1).mean())


def evaluate_sequence(methods: Sequence[Any], clips: Sequence[Motion] | str | os.PathLike[str], *,
                      protocol: SequenceProtocol | None = None, seeds: Sequence[int] = (0, 1, 2),
                      progress: bool = False) -> dict[str, Any]:
    """Run the sequence protocol for ``methods`` (:class:`estimators.evaluate.Method`; each window is one
    ``fit_to_joints`` call with the method's options). Returns JSON-able results."""
    protocol = protocol or SequenceProtocol()
    if isinstance(clips, (str, os.PathLike)):
        clips = read_motions(clips, progress=progress)
    ref = next((m.model for m in methods if m.model is not None), None)
    if ref is None:
        raise ValueError("at least one method needs a model (for the skeleton and its parts)")
    sk = ref.skeleton
    wins = sequence_windows(clips, protocol)
    truths = [w.positions(include_end_sites=True) for w in wins]
    pp = point_parts(ref.layout.parts, sk.names, sk.end_site_parents)
    for meth in methods:  # warm-up, not timed
        if meth.model is not None:
            fit_to_joints(meth.model, truths[0][:8], **meth.options)
    per: dict[str, list[list[dict[str, Any]]]] = {m.name: [] for m in methods}
    fps: dict[str, list[float]] = {m.name: [] for m in methods}
    occ_share: list[float] = []
    bar = tqdm(total=len(seeds) * len(methods), desc="evaluate sequence", disable=not progress)
    for s in seeds:
        sims = [simulate_sequence(t, pp, protocol, seed=np.random.default_rng(np.random.SeedSequence([int(s), i, 7])))
                for i, t in enumerate(truths)]
        occ_share.append(float(np.mean([x.occluded.any(1).mean() for x in sims])))
        for meth in methods:
            bar.set_postfix(seed=s, method=meth.name)
            scores, secs = [], 0.0
            for x in sims:
                if meth.model is None:
                    pred, valid = x.joints, ~x.occluded
                else:
                    t0 = time.perf_counter()
                    pred = fit_to_joints(meth.model, x.joints, x.confidence, **meth.options).joints
                    secs += time.perf_counter() - t0
                    valid = None
                sc = score_frames(pred, x.truth, visible=~x.occluded, occluded=x.occluded, parts=pp, skeleton=sk,
                                  pred_valid=valid)
                sc["accel_error"] = acceleration_error(pred, x.truth) if valid is None else None
                scores.append(sc)
            per[meth.name].append(scores)
            n = sum(t.shape[0] for t in truths)
            fps[meth.name].append(n / secs if secs > 0 else math.nan)
            bar.update(1)
    bar.close()
    out: dict[str, Any] = {}
    for meth in methods:
        out[meth.name] = _aggregate(per[meth.name], fps[meth.name])
        out[meth.name]["description"] = meth.description
        out[meth.name]["options"] = {k: (v if isinstance(v, (int, float, str, bool, type(None), list, tuple, dict))
                                         else repr(v)) for k, v in meth.options.items()}
        so_ = out[meth.name]["options"].get("sequence_options")
        if isinstance(so_, dict) and so_.get("hidden_prior") is not None:  # an object: JSON gets its repr
            out[meth.name]["options"]["sequence_options"] = {**so_, "hidden_prior": repr(so_["hidden_prior"])}
    return {
        "protocol": {"name": "sequence", **asdict(protocol), "clips": [c.name for c in clips],
                     "windows": [w.name for w in wins], "frames": int(sum(t.shape[0] for t in truths)),
                     "points_per_frame": int(truths[0].shape[1]), "seeds": [int(s) for s in seeds],
                     "frames_with_hidden_points_per_seed": occ_share},
        "methods": out,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
    }


def _aggregate(per_seed: list[list[dict[str, Any]]], fps: list[float]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in SEQUENCE_METRICS:
            A = np.array([[np.nan if w.get(k) is None else float(w[k]) for w in seed] for seed in per_seed])
            if np.isnan(A).all():
                out[k] = None
                continue
            sm = np.nanmean(A, axis=1)
            out[k] = float(np.nanmean(sm))
            out.setdefault("spread", {})[k] = {"std_seeds": float(np.nanstd(sm)), "per_seed": sm.tolist(),
                                               "std_windows": float(np.nanstd(np.nanmean(A, axis=0)))}
        parts = list(per_seed[0][0]["parts"])
        out["parts"] = {}
        for p in parts:
            A = np.array([[np.nan if w["parts"].get(p) is None else w["parts"][p] for w in seed] for seed in per_seed])
            out["parts"][p] = None if np.isnan(A).all() else float(np.nanmean(A))
    f = np.array(fps, dtype=np.float64)
    out["fps"] = None if np.isnan(f).all() else float(np.nanmean(f))
    return out


def format_sequence_table(results: Mapping[str, Any]) -> str:
    """A printable table: mean +- std over seeds (mm; PCK in %; acceleration error mm/frame^2)."""
    cols = [("mpjpe", "all"), ("mpjpe_visible", "visible"), ("mpjpe_occluded", "occluded"), ("pa_mpjpe", "PA"),
            ("pck50", "PCK50"), ("accel_error", "accel"), ("fps", "fps")]
    lines = format_metric_rows(results["methods"], cols, name_width=15, width=14, fps_spread=False)
    p = results["protocol"]
    lines.append(f"({p['frames']} frames in {len(p['windows'])} windows of {p['window_seconds']:g} s at "
                 f"{p['fps']:g} fps from {len(p['clips'])} clips; a leg hidden {p['occlusion_min']:g}-"
                 f"{p['occlusion_max']:g} s at a time, {100 * p['occlusion_fraction']:.0f} % of the time; drop-outs "
                 f"{100 * p['dropout_fraction']:.0f} %; noise {p['noise']}; seeds {p['seeds']}; mean +- std over seeds)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- methods
def sequence_methods(model: DogModel, names: Sequence[str], *, smoothness: float = 1.0,
                     flat_dynamics: DogModel | None = None, per_frame_model: DogModel | None = None,
                     fit_options: Mapping[str, Any] | None = None, sequence_options: Mapping[str, Any] | None = None,
                     hidden_prior: Any = None) -> list[Any]:
    """The sequence protocol's methods. ``model``: the H-GPLVM with dynamics (``hgplvm_dynamics``);
    ``per_frame_model``: the model of the per-frame baselines (default ``model``); ``hidden_prior``: the
    :class:`~estimators.temporal_prior.HiddenLeafPrior` of ``hgplvm_hidden`` (``hgplvm_whole`` with it)."""
    from .baselines import pca_model, pose_library
    from .evaluate import Method

    fo = dict(fit_options or {})
    # the baselines' whole-clip fits never complete missing points (hgplvm_complete does), whatever the file has
    so = {"fps": 30.0, "completion": 0.0, **dict(sequence_options or {})}
    base = per_frame_model or model
    out = []
    for n in names:
        if n == "raw":
            out.append(Method("raw", None, {}, "the simulated joints (visible only)"))
        elif n == "hgplvm":
            out.append(Method("hgplvm", base, {**fo}, "H-GPLVM per frame"))
        elif n == "hgplvm_smooth":
            out.append(Method("hgplvm_smooth", base, {**fo, "sequence": True, "dynamics": False,
                                                      "smoothness": smoothness},
                              f"H-GPLVM per frame + joint smoothing (smoothness {smoothness:g})"))
        elif n == "hgplvm_dynamics":
            out.append(Method("hgplvm_dynamics", model, {**fo, "sequence": True, "sequence_options": so},
                              "H-GPLVM, whole clip with the learnt dynamics"))
        elif n == "hgplvm_whole":
            whole = {**so, "dynamics_weight": 0.0}
            out.append(Method("hgplvm_whole", base, {**fo, "sequence": True, "sequence_options": whole},
                              "H-GPLVM (the per-frame model), whole clip without dynamics"))
        elif (em := _encoder_method(n, base, fo, so)) is not None:
            out.append(em)
        elif n == "hgplvm_hidden":
            if hidden_prior is None:
                raise ValueError("hgplvm_hidden needs a hidden_prior (estimators.temporal_prior.HiddenLeafPrior)")
            whole = {**so, "dynamics_weight": 0.0, "hidden_prior": hidden_prior}
            out.append(Method("hgplvm_hidden", base, {**fo, "sequence": True, "sequence_options": whole},
                              f"hgplvm_whole with targets for hidden legs over time ({hidden_prior!r})"))
        elif n == "flat_dynamics":
            if flat_dynamics is None:
                raise ValueError("flat_dynamics needs a trained flat GPLVM with dynamics (--flat-model)")
            out.append(Method("flat_dynamics", flat_dynamics, {**fo, "sequence": True, "sequence_options": so},
                              "flat GPLVM, whole clip with the same dynamics"))
        elif n == "pca":
            q = sum(x.latent_dim for x in base.prior.nodes.values())
            out.append(Method("pca", pca_model(base, q), {**fo, "free": "root"}, f"PCA prior per frame, {q} components"))
        elif n == "nn":
            lib = pose_library(base)
            out.append(Method("nn", lib, {**fo, "free": "none"}, f"nearest of {lib.prior.num_frames} training poses"))
        else:
            raise ValueError(f"unknown method {n!r}; choose from raw, hgplvm, hgplvm_smooth, hgplvm_dynamics, "
                             "hgplvm_whole, hgplvm_whole_encoder, hgplvm_hidden, encoder, encoder_refine, encoder_fast, encoder_filter, "
                             "encoder_complete_filter, encoder_points, "
                             "window_encoder, window_encoder_filter, "
                             "hgplvm_window, hgplvm_complete, flat_dynamics, pca, nn")
    return out


def _encoder_method(n: str, base: DogModel, fo: dict[str, Any], so: dict[str, Any]) -> Any:
    """The sequence protocol's methods from the model's encoders (None for another name)."""
    from .evaluate import Method

    if n == "hgplvm_whole_encoder":
        whole = {**so, "dynamics_weight": 0.0, "start": "encoder"}
        return Method("hgplvm_whole_encoder", base, {**fo, "sequence": True, "sequence_options": whole},
                      "H-GPLVM whole clip (as hgplvm_whole) from the dog encoder's start")
    if n == "encoder_fast":
        from .dog_encoder import FAST_OPTIONS

        return Method(n, base, {**FAST_OPTIONS, **fo}, "the fast setting per frame: the encoder's first network "
                      "alone, no reported objective (FAST_OPTIONS)")
    if n in ("encoder", "encoder_refine"):
        from .dog_encoder import REFINE_ITERATIONS

        k = 0 if n == "encoder" else REFINE_ITERATIONS
        return Method(n, base, {**fo, "init": "encoder", "refine": k},
                      "the dog encoder alone, per frame" if k == 0 else
                      f"per frame from the dog encoder's start, {k} iterations")
    if n == "window_encoder":
        return Method(n, base, {**fo, "init": "window_encoder", "refine": 0},
                      "the window encoder alone (the frames around each one)")
    if n in ("encoder_filter", "window_encoder_filter", "encoder_complete_filter", "encoder_points"):
        from .temporal_filter import DEFAULT_SIGMA, FOOTAGE_OPTIONS

        init = "window_encoder" if n.startswith("window") else "encoder"
        opts = (FOOTAGE_OPTIONS if n == "encoder_points" else {"temporal_filter": DEFAULT_SIGMA} if "complete" not in n
                else {k: v for k, v in FOOTAGE_OPTIONS.items() if k != "point_refine"})  # session 11's footage path
        opts = {**opts, **fo}
        return Method(n, base, {**opts, "init": init, "refine": 0},
                      f"the {init.replace('_', ' ')} alone"
                      f"{', missing points from the completion network' if opts.get('completion') else ''}, its answer "
                      f"filtered over time (temporal_filter {opts['temporal_filter']:g} frames)"
                      f"{', moved onto the points network' if opts.get('point_refine') else ''}")
    if n == "hgplvm_window":
        from .window_encoder import WindowEncoderTargets

        whole = {**so, "dynamics_weight": 0.0, "start": "window_encoder", "start_refine": 0,
                 "hidden_prior": WindowEncoderTargets()}
        return Method(n, base, {**fo, "sequence": True, "sequence_options": whole},
                      "H-GPLVM whole clip from the window encoder's start, its hidden legs as targets")
    if n == "hgplvm_complete":
        from .completion import DEFAULT_CONFIDENCE

        whole = {**so, "dynamics_weight": 0.0, "completion": DEFAULT_CONFIDENCE}
        return Method(n, base, {**fo, "sequence": True, "sequence_options": whole},
                      f"H-GPLVM whole clip, missing points from the completion network (confidence "
                      f"{DEFAULT_CONFIDENCE:g})")
    return None


# ---------------------------------------------------------------------------------------------- command line
def run_cli(args: argparse.Namespace) -> int:
    """``hgplvm evaluate --protocol sequence``."""
    import json
    import sys

    from .evaluate import write_json

    if args.threads:
        torch.set_num_threads(args.threads)
    model = DogModel.load(args.model)

    def as_list(v: Any) -> list[str]:
        return [m.strip() for m in v.split(",") if m.strip()] if isinstance(v, str) else list(v)

    def as_dict(v: Any) -> dict[str, Any]:
        return json.loads(v) if isinstance(v, str) else dict(v or {})

    names = as_list(args.methods)
    if names == ["raw", "hgplvm", "hgplvm_root", "flat", "flat_total", "pca", "nn"]:  # the per-frame default
        names = ["raw", "hgplvm", "hgplvm_smooth", "hgplvm_dynamics", "flat_dynamics", "pca", "nn"]
        if not args.flat_model:
            names.remove("flat_dynamics")
    meths = sequence_methods(model, names, smoothness=args.smoothness,
                             flat_dynamics=DogModel.load(args.flat_model) if args.flat_model else None,
                             per_frame_model=DogModel.load(args.per_frame_model) if args.per_frame_model else None,
                             fit_options=as_dict(args.fit_options), sequence_options=as_dict(args.sequence_options))
    noise = args.noise  # a preset name: checked by the command line (estimators.cli.evaluate)
    proto = SequenceProtocol(window_seconds=args.window_seconds, windows_per_clip=args.windows_per_clip,
                             dropout_fraction=args.dropout_fraction, noise=noise)
    seeds = [int(s) for s in as_list(args.seeds)]
    res = evaluate_sequence(meths, args.clips, protocol=proto, seeds=seeds, progress=args.progress)
    res["command"] = "hgplvm " + " ".join(sys.argv[1:]) if args.record_command else None
    print(format_sequence_table(res))
    if args.json:
        write_json(res, args.json)
        print(f"wrote {args.json}")
    return 0

