"""Validation study of the dog encoder (estimators.dog_encoder) on held-out TRAINING clips.

Trains a dog encoder on a trained model with the frames of the validation clips left out (the model itself
may have seen some of them: say so when you report), then fits the protocol's default simulated network
output (seed 0, every 20th frame) of the validation clips (training clips 4, 13, 22, 31 of the sorted
folder, the fitting section's split) with the multi-start default and with the encoder (alone, and with
``--refine`` iterations), printing frames/s, MPJPE all / visible / occluded (mm) and the load average.
Test clips are never read.

Run: ``python bench/bench_encoder.py --model MODEL [--hidden 256,256] [--steps 800] [--tune-steps 800]
[--draws 6] [--every 20] [--heads K] [--fit-targets] [--online [--tune-every K] [--mirror]] [--weight-decay W]
[--start FILE] [--refine 0,5,10,10s1] [--save OUT]`` (``KsP``: the
encoder's start and the multi-start's ``P`` best, ``K`` iterations, hypotheses combined: fit option
``encoder_starts=P``). ``--load FILE`` skips the training (FILE's encoder, trained without the validation
clips); ``--diagnose`` then prints where the encoder's error comes from: MPJPE and PA-MPJPE (pose) and the
error after the best rigid transform to the truth (the global transform's share), per part; the encoder on
the clean truth (every point visible) beside the multi-start on it; the canonicalisation's yaw error against
the clean frame's; the encoder with the clean frame's canonical transform (oracle canonicalisation); the
distance of its latents from the multi-start's optimum in lengthscales.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimators.dog import DogModel, bvh_files, read_motions  # noqa: E402
from estimators.dog_encoder import dog_encoder, train_dog_encoder  # noqa: E402
from estimators.fitting import fit_to_joints  # noqa: E402
from estimators.metrics import score_frames  # noqa: E402
from estimators.simulate import point_parts, simulate_network  # noqa: E402

VALIDATION = (4, 13, 22, 31)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--train", default=str(ROOT.parent / "shared" / "data" / "mann-dog" / "train"))
    ap.add_argument("--hidden", default="256,256")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--tune-steps", type=int, default=800)
    ap.add_argument("--draws", type=int, default=6)
    ap.add_argument("--heads", type=int, default=1, help="latent hypotheses per frame (min-over-K training)")
    ap.add_argument("--fit-targets", action="store_true", help="stage 1 also on the fitted latents of the clips' poses")
    ap.add_argument("--tune-lr", type=float, default=3e-4)
    ap.add_argument("--tune-batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--online", action="store_true", help="stage 2 simulated afresh per batch")
    ap.add_argument("--tune-every", type=int, default=1, help="with --online: stage 2's pool, every k-th frame")
    ap.add_argument("--mirror", action="store_true", help="with --online: half of stage 2's poses mirrored")
    ap.add_argument("--weight-decay", type=float, default=0.0, help="AdamW weight decay of stage 2")
    ap.add_argument("--residual-prior", type=float, default=-1.0,
                    help="the feature-residual head with this weight of the fit's residual prior (>= 0; "
                         "default -1: no head, the recipe of the runs recorded before session 8)")
    ap.add_argument("--start", default=None, help="a model file whose encoder (trained without the validation "
                    "clips) stage 2 continues: stage 1 skipped")
    ap.add_argument("--load", default=None, help="a model file with a trained encoder: skip training")
    ap.add_argument("--every", type=int, default=20, help="extra poses: every k-th frame of the other training clips")
    ap.add_argument("--refine", default="0,5,10", help="K or KsP items (see the module docstring)")
    ap.add_argument("--no-starts", action="store_true", help="skip the multi-start reference")
    ap.add_argument("--save", default=None, help="write the model with the encoder here")
    ap.add_argument("--diagnose", action="store_true", help="where the encoder alone's error comes from")
    args = ap.parse_args()
    torch.set_num_threads(1)
    dm = DogModel.load(args.load or args.model)
    files = bvh_files(args.train)
    val_names = [files[i].stem for i in VALIDATION]
    clips = sorted(dm.info.get("clips", []))
    held = [clips.index(n) for n in val_names if n in clips]
    seq = dm.prior.sequences.numpy()
    rows = np.flatnonzero(~np.isin(seq, held)) if clips else None
    others = [read_motions(f)[0] for i, f in enumerate(files) if i not in VALIDATION]
    what = (f"the encoder of {args.load}" if args.load else
            f"encoder trained on {len(rows) if rows is not None else '?'} of {seq.size} model frames + every "
            f"{args.every}th frame of {len(others)} other training clips")
    print(f"validation clips {val_names}; {what}; load {os.getloadavg()[0]:.1f}", flush=True)
    if args.load is None:
        _, rec = train_dog_encoder(dm, hidden=tuple(int(h) for h in args.hidden.split(",")), steps=args.steps,
                                   tune_steps=args.tune_steps, draws=args.draws, rows=rows, motions=others,
                                   every=args.every, seed=0, heads=args.heads, fit_targets=args.fit_targets,
                                   lr=args.lr, tune_lr=args.tune_lr, tune_batch=args.tune_batch,
                                   online=args.online, tune_every=args.tune_every, mirror=args.mirror,
                                   weight_decay=args.weight_decay, residual=args.residual_prior >= 0,
                                   residual_prior=max(args.residual_prior, 0.0),
                                   start=dog_encoder(DogModel.load(args.start)) if args.start else None)
        rmse = rec["tune_rmse_mm"]
        s1 = "-" if rec["loss"] is None else f"{rec['loss']:.2f}"
        print(f"encoder: {rec['seconds']:.0f} s (stage 2 {rec['tune_seconds']:.0f} s on {rec['tune_poses']} poses, "
              f"online {rec['online']}, mirror {rec['mirror']}; fits {rec['fit_seconds']:.0f} s; {rec['samples']} samples of "
              f"{rec['poses']} poses; stage 1 loss {s1}, decoded-pose RMSE "
              f"{'-' if rmse is None else f'{rmse:.1f}'} mm); load {os.getloadavg()[0]:.1f}", flush=True)
    if args.save:
        dm.save(args.save)
    sk = dm.skeleton
    pp = point_parts(dm.layout.parts, sk.names, sk.end_site_parents)
    val = [read_motions(files[i])[0].subsample(20) for i in VALIDATION]
    sims = [simulate_network(m.positions(include_end_sites=True), pp, "default",
                             seed=np.random.default_rng(np.random.SeedSequence([0, i]))) for i, m in enumerate(val)]
    X = np.concatenate([s.joints for s in sims])
    C = np.concatenate([s.confidence for s in sims])
    G = np.concatenate([s.truth for s in sims])
    O = np.concatenate([s.occluded for s in sims])
    fit_to_joints(dm, X[:4], C[:4])
    fit_to_joints(dm, X[:4], C[:4], init="encoder", refine=2)
    if args.diagnose:
        diagnose(dm, X, C, G, O, pp)
    configs = [] if args.no_starts else [("starts", {})]
    for item in args.refine.split(","):  # K (encoder start + K iterations) or KsP (and P multi-start starts)
        k, _, p = item.partition("s")
        configs.append((f"enc{item}", {"init": "encoder", "refine": int(k), "encoder_starts": int(p or 0)}))
    for name, kw in configs:
        l0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        res = fit_to_joints(dm, X, C, **kw)
        dt = time.perf_counter() - t0
        sc = score_frames(res.joints, G, visible=~O, occluded=O, parts=pp, skeleton=sk)
        evals = sum(v for k, v in res.timings.items() if k.endswith("_row_evals"))
        print(f"{name:<8}{X.shape[0] / dt:9.1f} fps {evals:6.1f} evals/frame {sc['mpjpe']:7.2f}{sc['mpjpe_visible']:7.2f}"
              f"{sc['mpjpe_occluded']:7.2f}   load {l0:.1f}", flush=True)


def _rigid_to_truth(J: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Each frame of J (T, P, 3) moved by its best rotation and translation onto the truth G (no scale)."""
    out = np.empty_like(J)
    for i in range(J.shape[0]):
        pc, gc = J[i] - J[i].mean(0), G[i] - G[i].mean(0)
        U, _, Vt = np.linalg.svd(pc.T @ gc)
        d = np.sign(np.linalg.det(U @ Vt))
        out[i] = pc @ (U @ np.diag([1.0, 1.0, d]) @ Vt) + G[i].mean(0)
    return out


def diagnose(dm, X, C, G, O, pp) -> None:
    """Where the encoder alone's error comes from (see the module docstring); training clips only."""
    import estimators.dog_encoder as de
    from estimators.alignment import up_rotation
    from estimators.metrics import joint_errors
    from estimators.weights import fitting_weights

    sk = dm.skeleton

    def line(name, J, extra=""):
        s = score_frames(J, G, visible=~O, occluded=O, parts=pp, skeleton=sk)
        parts = " ".join(f"{k}={v:.1f}" for k, v in s["parts"].items())
        print(f"  {name:<26} all {s['mpjpe']:6.2f} vis {s['mpjpe_visible']:6.2f} occ {s['mpjpe_occluded']:6.2f} "
              f"PA {s['pa_mpjpe']:6.2f} | {parts} {extra}", flush=True)

    runs = {}
    for name, kw in [("starts", {}), ("nn", {"free": "none"}), ("enc0", {"init": "encoder", "refine": 0})]:
        t0 = time.perf_counter()
        runs[name] = r = fit_to_joints(dm, X, C, **kw)
        line(name, r.joints, f"{X.shape[0] / (time.perf_counter() - t0):.0f} fps")
        line(name + " rigid to truth", _rigid_to_truth(r.joints, G))
    ones = np.ones(G.shape[:2])
    line("enc0 on the clean truth", fit_to_joints(dm, G, ones, init="encoder", refine=0).joints)
    line("starts on the clean truth", fit_to_joints(dm, G, ones).joints)
    enc = de.dog_encoder(dm)
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    U = up_rotation(u)
    sigma = torch.full((3,), 0.015, dtype=torch.float64)
    W = fitting_weights(X, sk, C)
    _, Rn, _ = enc.canonicalise(torch.as_tensor(np.nan_to_num(X)), torch.as_tensor(W), u, U, sigma)
    _, Rt, tt = enc.canonicalise(torch.as_tensor(G), torch.as_tensor(ones), u, U, sigma)
    rel = Rn.transpose(-1, -2) @ Rt
    ang = torch.rad2deg(torch.acos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))).numpy()
    print(f"  canonical yaw, noisy against the clean frame's: median {np.median(ang):.1f} deg, 90th percentile "
          f"{np.percentile(ang, 90):.1f}, max {ang.max():.1f}; {(ang > 30).sum()} frames over 30, "
          f"{(ang > 90).sum()} over 90 (flips)")
    original = de.DogEncoder.canonicalise
    de.DogEncoder.canonicalise = lambda self, a, *rest, **kw: ((a - tt[:, None]) @ Rt, Rt, tt)
    try:
        line("enc0, oracle canonical", fit_to_joints(dm, X, C, init="encoder", refine=0).joints)
    finally:
        de.DogEncoder.canonicalise = original
    if enc.heads > 1:  # each head forced, then the best head per frame by the truth (an oracle pick)
        full = de.DogEncoder.latent_heads
        errs = []
        for k in range(enc.heads):
            de.DogEncoder.latent_heads = lambda self, c, v, k=k: {n: h[:, k:k + 1] for n, h in full(self, c, v).items()}
            try:
                J = fit_to_joints(dm, X, C, init="encoder", refine=0).joints
            finally:
                de.DogEncoder.latent_heads = full
            line(f"enc0, head {k} only", J)
            errs.append(joint_errors(J, G).mean(1))
        E = np.stack(errs, 1)
        print(f"  enc0 with the oracle head per frame: all {E.min(1).mean():.2f} (the data term's pick: "
              f"{joint_errors(runs['enc0'].joints, G).mean():.2f}; heads' mean {E.mean():.2f})")
    for n in dm.prior.nodes:
        ls = dm.prior.nodes[n].lengthscale.detach().numpy().reshape(-1)
        d = np.sqrt((((runs["starts"].latents[n] - runs["enc0"].latents[n]) / ls) ** 2).sum(1))
        print(f"  node {n:<16} |z_enc0 - z_starts| / lengthscale: median {np.median(d):.2f}, 90th {np.percentile(d, 90):.2f}")
    e0 = joint_errors(runs["enc0"].joints, G).mean(1) - joint_errors(runs["starts"].joints, G).mean(1)
    occ = O.any(1)
    print(f"  enc0 minus starts per frame (mm): median {np.median(e0):.1f}, frames with a leg missing "
          f"{e0[occ].mean():.1f}, others {e0[~occ].mean():.1f}", flush=True)


if __name__ == "__main__":
    main()
