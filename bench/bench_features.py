"""Choose the rotation representation of the feature columns by measurement (MANN training clips only).

For each representation (6-D, axis-angle relative to the mean rotation, quaternion relative to the mean
with w >= 0, Euler angles as a baseline) it prints

- the round-trip error: features -> inverse -> FK against the clip's own FK (max over frames, metres);
- how often the representation sits near its cut (axis-angle / quaternion: rotation from the mean
  > 2.5 rad; Euler: middle angle within 10 degrees of gimbal lock);
- the reconstruction error of a PCA with a fixed number of components fitted on features of training
  frames, applied to held-out frames of the training clips (never the test clips), as the mean joint-position
  error (MPJPE, mm, 21 joints) after FK in the heading frame. Two splits: interleaved frames (train on
  frames t % 20 == 0 of every clip, reconstruct t % 20 == 10), and held-out clips (every 5th training clip
  in name order is held out; the others give the training frames); two scalings: columns centred and each
  part scaled by its RMS (as the H-GPLVM's leaves see them), and centred only;
- the speed of from_features + FK, forward and backward, for 4096 frames (seconds, this machine);
- for the heading: the largest frame-to-frame jump of the heading and the smallest norm of the forward
  vector over all training frames, for three heading rules (hip x axis alone, lateral z axis alone, their sum).

The decision and its reasons are in the docstring of ``skeleton/features.py`` and in ``bench/RESULTS.md``.

Run: ``python bench/bench_features.py`` (4-9 minutes on the shared 2-core machine; ``--step 40`` halves it).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skeleton import forward_kinematics, read_bvh  # noqa: E402
from skeleton.features import REPRESENTATIONS, FeatureLayout  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "mann-dog" / "train"


def mann_parts():
    from skeleton.dogs import MANN_PARTS

    return MANN_PARTS


def heading_rules(motions):
    rules = {}
    for m in motions:
        R = m.rotations[:, 0]
        fx = np.stack([R[:, 0, 0], -R[:, 2, 0]], 1)  # horizontal x axis as (cos, sin) of the heading
        fz = np.stack([R[:, 2, 2], R[:, 0, 2]], 1)  # up x z, same convention
        for k, v in (("hip x axis", fx), ("lateral z rotated 90 deg", fz), ("sum (default)", fx + fz)):
            a = np.arctan2(v[:, 1], v[:, 0])
            jump = np.abs(np.angle(np.exp(1j * np.diff(a)))).max() if len(a) > 1 else 0.0
            n = np.linalg.norm(v, axis=1)
            r = rules.setdefault(k, [0.0, np.inf, 0, 0])
            r[0] = max(r[0], jump)
            r[1] = min(r[1], n.min())
            r[2] += int((n < 0.1).sum())
            r[3] += len(n)
    return rules


def positions(layout, Y):
    R, p = layout.from_features(torch.as_tensor(Y))
    return forward_kinematics(layout.skeleton, R, p).numpy()


def pca_errors(layout, Ytr, Yte, k, scaled, per_part=False):
    """Per-frame MPJPE (mm) of held-out frames reconstructed by a PCA of the training features.

    ``per_part``: one PCA of ``k`` components per part (the linear analogue of the H-GPLVM's leaves),
    otherwise one PCA of ``k`` components over all columns.
    """
    mu = Ytr.mean(0)
    scale = np.ones(layout.num_columns)
    if scaled:
        for a, b in layout.part_columns.values():
            scale[a:b] = np.sqrt(((Ytr[:, a:b] - mu[a:b]) ** 2).mean())
    Z = (Ytr - mu) / scale
    Zte = (Yte - mu) / scale
    blocks = list(layout.part_columns.values()) if per_part else [(0, layout.num_columns)]
    rec = np.empty_like(Zte)
    for a, b in blocks:
        _, _, vt = np.linalg.svd(Z[:, a:b], full_matrices=False)
        V = vt[:k].T
        rec[:, a:b] = Zte[:, a:b] @ V @ V.T
    rec = rec * scale + mu
    P0 = positions(layout, Yte)
    P1 = positions(layout, rec)
    return 1000 * np.linalg.norm(P1 - P0, axis=-1).mean(-1)


def feature_jumps(layout, motions, jump=1.0, turn=0.2):
    """Consecutive 60-fps frame pairs where a joint's columns move by more than ``jump`` while its
    rotation turns by less than ``turn`` rad: discontinuities of the representation (its cut)."""
    count = 0
    pairs = 0
    for m in motions:
        Y, _ = layout.to_features(m)
        F = Y[:, layout._rot_cols]  # (T, Jm, d)
        dF = np.linalg.norm(np.diff(F, axis=0), axis=-1)
        R, _ = layout.from_features(torch.as_tensor(Y))
        R = R.numpy()[:, layout._order]
        c = np.einsum("tjik,tjik->tj", R[1:], R[:-1])  # trace(R1^T R0)
        ang = np.arccos(np.clip((c - 1) / 2, -1, 1))
        count += int(((dF > jump) & (ang < turn)).sum())
        pairs += dF.size
    return count, pairs


def near_cut_frames(layout, Y):
    """``(T,)`` bool: frames where some joint is more than 2.5 rad from the layout's reference rotation."""
    aa = layout.with_representation("axis_angle")
    R, _ = layout.from_features(torch.as_tensor(Y))
    Ya, _, _ = aa.encode(R, torch.zeros(R.shape[:-3] + (3,), dtype=R.dtype))
    ang = np.linalg.norm(Ya.numpy()[:, aa._rot_cols], axis=-1)
    return ang, (ang > 2.5).any(-1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--step", type=int, default=20, help="frame step of the PCA training frames")
    ap.add_argument("--components", type=int, nargs="+", default=[5, 10, 20])
    ap.add_argument("--folds", type=int, default=5, help="folds of the held-out-clips split")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    files = sorted(DATA.glob("*.bvh"))
    if not files:
        sys.exit(f"no MANN training clips in {DATA}")
    t0 = time.time()
    motions = [read_bvh(f) for f in files]
    T = sum(m.num_frames for m in motions)
    print(f"{len(motions)} MANN training clips, {T} frames, read in {time.time() - t0:.1f} s")

    print("\nHeading rules over all training frames (60 fps):")
    print(f"  {'rule':28s} {'max jump (deg)':>15s} {'min |forward|':>14s} {'frames |f|<0.1':>15s}")
    for k, (jump, nmin, nbad, ntot) in heading_rules(motions).items():
        print(f"  {k:28s} {np.degrees(jump):15.1f} {nmin:14.3f} {nbad:9d} / {ntot}")

    s, h = args.step, args.step // 2
    train = [m.slice(0, None, s) for m in motions]
    held = [m.slice(h, None, s) for m in motions]
    splits = {"interleaved": [(train, held)]}
    splits[f"{args.folds}-fold clips"] = [
        ([m for i, m in enumerate(train) if i % args.folds != f], [m for i, m in enumerate(held) if i % args.folds == f])
        for f in range(args.folds)
    ]
    configs = [(k, sc) for k in args.components for sc in (True, False)] + [("3/part", True)]
    parts = mann_parts()
    sk = motions[0].skeleton

    results: dict = {}
    for rep in REPRESENTATIONS:
        row: dict = {}
        for split, folds in splits.items():
            errs = {c: [] for c in configs}
            near = []
            for tr, te in folds:
                layout = FeatureLayout.for_skeleton(sk, parts, representation=rep, reference=tr)
                Ytr = np.concatenate([layout.to_features(m)[0] for m in tr])
                Yte = np.concatenate([layout.to_features(m)[0] for m in te])
                for k, sc in configs:
                    if k == "3/part":
                        errs[(k, sc)].append(pca_errors(layout, Ytr, Yte, 3, sc, per_part=True))
                    else:
                        errs[(k, sc)].append(pca_errors(layout, Ytr, Yte, k, sc))
                near.append(near_cut_frames(layout, Yte)[1])
            near = np.concatenate(near)
            for c in configs:
                e = np.concatenate(errs[c])
                row[(split, c)] = (e.mean(), np.percentile(e, 95), e[near].mean() if near.any() else np.nan)
            row[(split, "near")] = near.mean()
        # round trip (60 fps held-out frames), share near the cut per joint, speed
        layout = FeatureLayout.for_skeleton(sk, parts, representation=rep, reference=train)
        err = 0.0
        for m in held:
            Y, hd = layout.to_features(m)
            R, p = layout.restore(*layout.from_features(torch.as_tensor(Y)), hd)
            P = forward_kinematics(sk, R, p, include_end_sites=True).numpy()
            err = max(err, np.abs(P - m.positions(include_end_sites=True)).max())
        row["jumps"] = feature_jumps(layout, motions)
        Yh = np.concatenate([layout.to_features(m)[0] for m in held])
        ang, _ = near_cut_frames(layout, Yh)
        row["near_joint"] = (ang > 2.5).mean(0)
        if rep == "euler":
            mid = Yh[:, layout._rot_cols][..., 1]
            row["near_joint"] = (np.abs(np.abs(mid) - np.pi / 2) < np.radians(10)).mean(0)
        row["joints"] = [sk.names[j] for j in layout._order]
        row["roundtrip"] = err
        row["D"] = layout.num_columns
        Yb = torch.as_tensor(np.resize(Yh, (4096, layout.num_columns))).requires_grad_(True)
        times = []
        for _ in range(7):
            t = time.perf_counter()
            R, p = layout.from_features(Yb)
            forward_kinematics(sk, R, p).square().sum().backward()
            times.append(time.perf_counter() - t)
        row["speed"] = float(np.median(times))
        results[rep] = row
        print(f"  done {rep}", flush=True)

    print("\nPCA reconstruction MPJPE (mm, 21 joints, heading frame) of held-out frames of the training clips")
    print(f"  train frames t % {s} == 0, held-out frames t % {s} == {h} ({sum(m.num_frames for m in held)} frames);")
    print(f"  interleaved: PCA of all clips' training frames; {args.folds}-fold clips: clip i held out in fold i % {args.folds}")
    print("  k: components of one PCA over all columns; 3/part: 3 components per part (linear analogue of the leaves)")
    print("  scaled: columns centred and each part divided by its RMS (as the H-GPLVM leaves); raw: centred only")
    print("  each cell: mean (95th percentile) [mean over frames with a joint > 2.5 rad from its mean rotation]")
    names = [f"{k}{'' if k == '3/part' else (' scaled' if sc else ' raw')}" for k, sc in configs]
    for split in splits:
        near = results["sixd"][(split, "near")]
        print(f"\n  {split} ({100 * near:.1f} % of held-out frames have a joint > 2.5 rad from its mean)")
        print(f"  {'':14s} " + " ".join(f"{n:>19s}" for n in names))
        for rep, row in results.items():
            cells = " ".join(
                f"{row[(split, c)][0]:5.1f} ({row[(split, c)][1]:3.0f}) [{row[(split, c)][2]:4.0f}]" for c in configs
            )
            print(f"  {rep:14s} {cells}")
    scaled = [c for c in configs if c[1]]
    print("\n  mean over the scaled configurations and both splits (the H-GPLVM's view of the columns):")
    for rep, row in results.items():
        v = np.mean([row[(sp, c)][0] for sp in splits for c in scaled])
        vn = np.mean([row[(sp, c)][2] for sp in splits for c in scaled])
        print(f"  {rep:14s} {v:6.1f} mm   near-cut frames {vn:6.1f} mm")
    print("\n  D: columns; round trip: max error of features -> inverse -> FK (m, held-out frames, end sites included);")
    print("  jumps: joint-frame pairs (60 fps, all training frames) whose columns move > 1.0 while the joint turns")
    print("  < 0.2 rad (the representation's cut); speed: from_features + FK forward and backward, 4096 frames")
    print("  (s, median of 7, shared machine); near the cut: share of held-out frames, worst joint")
    print(f"  {'representation':14s} {'D':>4s} {'round trip':>10s} {'jumps':>16s} {'speed':>7s}  near the cut")
    for rep, row in results.items():
        nc = row["near_joint"]
        w = int(np.argmax(nc))
        jumps = f"{row['jumps'][0]} / {row['jumps'][1]}"
        print(f"  {rep:14s} {row['D']:4d} {row['roundtrip']:10.1e} {jumps:>16s} {row['speed']:7.3f}  "
              f"{nc[w]:.3f} ({row['joints'][w]})")
    for rep in ("axis_angle", "euler"):
        nc = results[rep]["near_joint"]
        what = "> 2.5 rad from the mean" if rep == "axis_angle" else "within 10 deg of gimbal lock"
        print(f"  {rep} {what}, share of frames per joint: " + ", ".join(
            f"{n} {v:.3f}" for n, v in zip(results[rep]["joints"], nc, strict=True) if v > 0.001))


if __name__ == "__main__":
    main()
