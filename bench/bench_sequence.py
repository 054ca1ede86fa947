"""The sequence protocol (docs/sequence_protocol.md) on the shared test clips: whole-clip fitting with the
learnt dynamics against per-frame fitting, per-frame + smoothing (its smoothness chosen on windows of
TRAINING clips), the same whole-clip fit with the per-frame model (``hgplvm_whole``), the flat GPLVM with
the same dynamics, PCA and nearest neighbour.

    M=runs/dog.safetensors            # hgplvm train ../shared/data/mann-dog/train --out $M --frames 2000 ...
    D=runs/dog_dyn.safetensors        # hgplvm train ... --every 2 --run 10 --dynamics '{"nodes": [...], "order": 2}'
    F=runs/flat_dyn.safetensors       # hgplvm train ... --tree flat --latent-dims 3 --every 2 --run 10 --dynamics ...
    python bench/bench_sequence.py --model $M --dynamics-model $D --flat-model $F \
        --train-clips ../shared/data/mann-dog/train --clips ../shared/data/mann-dog/test --seeds 0 \
        --windows-per-clip 2 --fit-options '{"smoothness": 1.0}' --json out.json

Validation (model selection): ``--validation-clips`` training clips (evenly spaced over the sorted list),
one window each, seed 100; the smoothness of ``hgplvm_smooth`` with the lowest MPJPE (all points) is kept.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _record import portable


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="per-frame H-GPLVM (today's model)")
    p.add_argument("--dynamics-model", default=None, help="H-GPLVM trained with --dynamics (hgplvm_dynamics)")
    p.add_argument("--flat-model", default=None, help="flat GPLVM trained with the same dynamics")
    p.add_argument("--train-clips", required=True)
    p.add_argument("--clips", required=True, help="test clips")
    p.add_argument("--seeds", default="0")
    p.add_argument("--windows-per-clip", type=int, default=1)
    p.add_argument("--max-clips", type=int, default=None, help="test on this many clips (evenly spaced, sorted)")
    p.add_argument("--window-seconds", type=float, default=4.0)
    p.add_argument("--validation-clips", type=int, default=4)
    p.add_argument("--smoothness", default="0.3,1,3", help="candidates for hgplvm_smooth (validation; one value: "
                   "no validation run)")
    p.add_argument("--methods", default="raw,hgplvm,hgplvm_smooth,hgplvm_dynamics,flat_dynamics,pca,nn",
                   help="also hgplvm_whole: the whole-clip fit (dynamics weight 0) with --model; hgplvm_hidden: "
                   "hgplvm_whole with estimators.temporal_prior.HiddenLeafPrior on --train-clips")
    p.add_argument("--hidden-prior", default=None, help="HiddenLeafPrior.from_clips keywords as JSON (hgplvm_hidden)")
    p.add_argument("--sequence-options", default=None, help="SequenceOptions as JSON")
    p.add_argument("--whole-variants", default=None, help="more whole-clip rows with --model, JSON "
                   "{name: SequenceOptions fields} (dynamics weight 0; e.g. today's settings as a baseline; "
                   "\"hidden_prior\": true: with hgplvm_hidden's targets; a dict: HiddenLeafPrior keywords on "
                   "hgplvm_hidden's particles, e.g. {\"weight\": 10}; \"window_targets\": a dict of "
                   "estimators.window_encoder.WindowEncoderTargets keywords: the window encoder's targets)")
    p.add_argument("--fit-options", default=None, help="FitOptions fields as JSON for the test methods (e.g. "
                   "smoothness for hgplvm_dynamics; hgplvm_smooth keeps its chosen smoothness)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from estimators.dog import DogModel, bvh_files, read_motions
    from estimators.evaluate import Method, write_json
    from estimators.evaluate_sequence import (
        SequenceProtocol,
        evaluate_sequence,
        format_sequence_table,
        sequence_methods,
    )

    base = DogModel.load(args.model)
    dyn = DogModel.load(args.dynamics_model) if args.dynamics_model else base
    flat = DogModel.load(args.flat_model) if args.flat_model else None
    so = json.loads(args.sequence_options) if args.sequence_options else {}
    t0 = time.perf_counter()
    # model selection on training clips
    files = sorted(bvh_files(args.train_clips))
    k = max(1, args.validation_clips)
    val_files = [files[round(i * (len(files) - 1) / max(1, k - 1))] for i in range(k)] if k > 1 else files[:1]
    val = read_motions(val_files)
    vproto = SequenceProtocol(window_seconds=args.window_seconds, windows_per_clip=1)
    cands = [float(s) for s in args.smoothness.split(",") if s.strip()]
    val_scores = {}
    for s in cands if len(cands) > 1 else []:
        m = sequence_methods(base, ["hgplvm_smooth"], smoothness=s)
        r = evaluate_sequence(m, val, protocol=vproto, seeds=[100])
        val_scores[s] = r["methods"]["hgplvm_smooth"]["mpjpe"]
        print(f"validation smoothness {s:g}: MPJPE {val_scores[s]:.2f} mm", flush=True)
    best = min(val_scores, key=val_scores.get) if val_scores else cands[0]
    print(f"chosen smoothness {best:g} ({time.perf_counter() - t0:.0f} s)", flush=True)
    names = [n.strip() for n in args.methods.split(",") if n.strip()]
    if flat is None and "flat_dynamics" in names:
        names.remove("flat_dynamics")
    if args.dynamics_model is None and "hgplvm_dynamics" in names:
        names.remove("hgplvm_dynamics")
    hp = None
    if "hgplvm_hidden" in names:  # the temporal conditional of the hidden legs on every training clip
        from estimators.temporal_prior import HiddenLeafPrior

        hp = HiddenLeafPrior.from_clips(base, read_motions(files), fps=30.0,
                                        **json.loads(args.hidden_prior or "{}"))
    meths = sequence_methods(dyn, names, smoothness=best, flat_dynamics=flat, per_frame_model=base,
                             sequence_options=so, hidden_prior=hp,
                             fit_options=json.loads(args.fit_options) if args.fit_options else None)
    fo = json.loads(args.fit_options) if args.fit_options else {}
    for name, v in (json.loads(args.whole_variants) if args.whole_variants else {}).items():
        wso = {"fps": 30.0, "completion": 0.0, **v, "dynamics_weight": 0.0}  # completion only when asked
        wt = wso.pop("window_targets", None)  # WindowEncoderTargets keywords: the window encoder's targets
        if wt is not None:
            from estimators.window_encoder import WindowEncoderTargets

            wso["hidden_prior"] = WindowEncoderTargets(**wt)
        hv = wso.get("hidden_prior")
        if hv is True or isinstance(hv, dict):  # hgplvm_hidden's targets (a dict: other keywords, its particles)
            if hp is None:
                raise SystemExit(f'--whole-variants {name}: "hidden_prior" needs hgplvm_hidden in --methods')
            wso["hidden_prior"] = hp if hv is True else HiddenLeafPrior(hp.conditional, match=hp.match, **hv)
        meths.append(Method(name, base, {**fo, "sequence": True, "sequence_options": wso},
                            f"H-GPLVM whole clip, sequence options {v}"))
    proto = SequenceProtocol(window_seconds=args.window_seconds, windows_per_clip=args.windows_per_clip)
    test = sorted(bvh_files(args.clips))
    if args.max_clips is not None and args.max_clips < len(test):
        test = [test[round(i * (len(test) - 1) / max(1, args.max_clips - 1))] for i in range(args.max_clips)]
    res = evaluate_sequence(meths, read_motions(test), protocol=proto, seeds=[int(s) for s in args.seeds.split(",")])
    res["validation"] = {"clips": [os.path.basename(f) for f in val_files], "smoothness_mpjpe": val_scores,
                         "chosen_smoothness": best}
    res["command"] = portable("python bench/bench_sequence.py " + " ".join(sys.argv[1:] if argv is None else argv))
    res["seconds"] = time.perf_counter() - t0
    for name, m in (("per-frame model", base), ("dynamics model", dyn), ("flat dynamics model", flat)):
        if m is not None:
            res.setdefault("models", {})[name] = {k: m.info.get(k) for k in ("num_frames", "iterations", "train_seconds")}
    print(format_sequence_table(res))
    if args.json:
        write_json(res, args.json)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
