"""The tree's own fills of a hidden leg after the dog encoder, per frame (issue #18, session 15).

The per-frame default (``init="encoder"``, refine 0) decodes the encoder's latents and feature residual. This
bench swaps, in every frame where a leaf (a leg) has no visible point, that leaf's decoded columns for a
prediction that only the tree can make, then scores the protocol exactly as ``hgplvm evaluate --methods
encoder`` (the harness's simulated network output, ``assemble``'s means):

- ``enc``: the encoder's own (the default; the baseline of the run),
- ``parent``: the leaf's latent as its parent's GP mean at the encoder's parent latent (the legs node's
  conditional of a child), its residual columns zeroed,
- ``mix``: the particle conditional's predictive mean (:class:`hgplvm.conditional.LeafConditional`, feature
  weights from the encoder's decoded visible leaves, K = 10 adaptive, bandwidth 0.5: ``project``'s default),
- ``blendA``: ``A`` x the encoder's columns + ``(1 - A)`` x ``mix``'s (e.g. ``blend0.85``),
- ``nores`` / ``allres0``: the encoder's latents with its feature residual zeroed on the hidden leaf / on
  every column (what the network's residual carries beyond the GP decode of its latents).

Measurement-only variants (a patch of the encoder path's decode inside this process), not options of the
library. Example (held-out split; V8CLIPS / $V8E as in bench/RESULTS.md)::

    python bench/bench_hidden_leg_fills.py --model $V8E --clips V8CLIPS --variants enc,parent,mix,blend0.85 \\
        --json bench/results/hidden_leg_fills_s15_v8.json
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _record import portable

import estimators.encoder_fit as ef
from estimators.dog import DogModel
from estimators.evaluate import default_methods, evaluate, write_json
from hgplvm.conditional import LeafConditional

BASE = ("enc", "parent", "mix", "nores", "allres0")


def _check(variant: str) -> None:
    if variant in BASE:
        return
    if variant.startswith("blend"):
        try:
            a = float(variant[5:])
        except ValueError:
            a = -1.0
        if 0 <= a <= 1:
            return
    raise SystemExit(f"unknown variant {variant!r}: choose from {', '.join(BASE)} or blendA with 0 <= A <= 1")


def _hidden(fitter: Any, model: Any, frames: torch.Tensor) -> torch.Tensor:
    unseen = ef._unseen_leaves(fitter, frames)
    none = torch.zeros(frames.numel(), dtype=torch.bool)
    h = torch.stack([unseen.get(leaf, none) for leaf in model.spec.leaves], 1)
    return h & ~h.all(1, keepdim=True)  # a frame with nothing visible keeps the encoder's


def _zero_residual(model: Any, z: dict[str, torch.Tensor], rows_of: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    r = z["residual"].clone()
    for leaf, rows in rows_of.items():
        if rows.any():
            r[rows.nonzero()[:, 0][:, None], model.leaf_columns(leaf)[None, :]] = 0
    return {**z, "residual": r}


def _fill(variant: str, decoder: Any, z: dict[str, torch.Tensor], hidden: torch.Tensor, cache: dict[str, Any]
          ) -> torch.Tensor:
    """The decoded features (B, D) of ``z`` with the hidden leaves' columns as ``variant`` fills them."""
    model = decoder.model
    leaves = list(model.spec.leaves)
    F_enc = decoder.features(z)
    if variant == "enc":
        return F_enc
    if variant in ("nores", "allres0"):
        rows = {leaf: hidden[:, k] if variant == "nores" else torch.ones_like(hidden[:, k])
                for k, leaf in enumerate(leaves)}
        return decoder.features(_zero_residual(model, z, rows))
    if variant == "parent":
        z2 = dict(z)
        for k, leaf in enumerate(leaves):
            rows = hidden[:, k]
            if rows.any():
                par = model.spec.parents(leaf)[0]
                z2[leaf] = torch.where(rows[:, None], decoder._children(par, z[par])[leaf], z[leaf])
        return decoder.features(_zero_residual(model, z2, dict(zip(leaves, hidden.T, strict=True))))
    if "mix" not in cache:
        cache["mix"] = LeafConditional(model, weights="features", neighbours=10, adaptive=True, bandwidth=0.5)
    scale, mean = decoder._scale.to(F_enc.dtype), decoder._mean.to(F_enc.dtype)
    Yn = (F_enc - mean) / scale
    F_mix = F_enc.clone()
    pf = cache["mix"].predictive_features({leaf: z[leaf] for leaf in leaves}, hidden,
                                          observed=(Yn, torch.ones_like(Yn, dtype=torch.bool)))
    for leaf, (rows, m, _) in pf.items():
        cols = model.leaf_columns(leaf)
        F_mix[rows[:, None], cols[None, :]] = m.to(F_mix.dtype) * scale[cols] + mean[cols]
    a = 0.0 if variant == "mix" else float(variant[5:])
    return a * F_enc + (1 - a) * F_mix


@contextlib.contextmanager
def filled(variant: str) -> Iterator[None]:
    """The encoder path's decode with ``variant``'s fill of hidden leaves (its objective not computed)."""
    orig, cache = ef._decoded_start, {}

    def decoded_start(fitter: Any, decoder: Any, frames: torch.Tensor, z: dict[str, torch.Tensor], objective: bool
                      ) -> tuple:
        from estimators.fit_state import Hypotheses

        with torch.no_grad():
            F = _fill(variant, decoder, z, _hidden(fitter, decoder.model, frames), cache)
            pose = fitter.body.pose(F)
            pts = fitter.body.points_of_pose(*pose)
            rows = torch.arange(frames.numel())
            R, t, _ = fitter._realign(fitter.y[frames], fitter.w[frames], pts @ fitter.U.T, rows[:, None])
        f = torch.full((frames.numel(),), float("nan"), dtype=fitter.dtype)
        return Hypotheses(z, R[:, 0] @ fitter.U, t[:, 0], f), None, F, pose, pts

    ef._decoded_start = decoded_start
    try:
        yield
    finally:
        ef._decoded_start = orig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="a dog model file with a dog encoder")
    p.add_argument("--clips", required=True)
    p.add_argument("--variants", default="enc,parent,mix,blend0.85,nores,allres0")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    variants = [v for v in a.variants.split(",") if v]
    for v in variants:
        _check(v)
    model = DogModel.load(a.model)
    meth = default_methods(model, ["encoder"], fit_options={"report_objective": False})
    seeds = tuple(int(s) for s in a.seeds.split(","))
    rows: dict[str, Any] = {}
    print(f"{'variant':<12}{'all':>8}{'visible':>9}{'hidden leg':>12}{'per seed (hidden)':>26}{'s':>7}")
    for v in variants:
        t0 = time.perf_counter()
        with filled(v):
            res = evaluate(meth, a.clips, every=a.every, seeds=seeds)["methods"]["encoder"]
        per = res["spread"]["mpjpe_occluded"]["per_seed"]
        rows[v] = {k: res[k] for k in ("mpjpe", "mpjpe_visible", "mpjpe_occluded")} | {"per_seed_occluded": per}
        ps = " / ".join(f"{x:.1f}" for x in per)
        print(f"{v:<12}{res['mpjpe']:>8.1f}{res['mpjpe_visible']:>9.1f}{res['mpjpe_occluded']:>12.1f}{ps:>26}"
              f"{time.perf_counter() - t0:>7.0f}", flush=True)
    if a.json:
        write_json(portable({"command": "python bench/bench_hidden_leg_fills.py " + " ".join(sys.argv[1:]),
                             "args": vars(a), "mm": rows}), a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
