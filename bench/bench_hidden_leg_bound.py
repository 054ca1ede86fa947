"""How much of the protocol's hidden-leg error a better hidden-leg predictor could remove.

One protocol fit (``fit_to_joints`` with the given FitOptions, the harness's simulated network output of
seed ``--seed``), then, in every frame where a whole leg has no visible point, the fitted pose's leg
features are replaced by

- ``fit``: the fit's own (its best hypothesis, the MAP pose; the harness scores the 4 hypotheses' mean),
- ``true``: the ground truth's leg features (a perfect hidden-leg predictor on this fitted body),
- ``knn_true`` / ``knn_fit``: k-NN regression (bench_hidden_leg's ``knn``, trained on every 2nd frame of
  ``--train-clips``) from the true / the fitted visible features,
- ``ridge_fit``, ``mean``: ridge from the fitted visible features, the training mean leg,

and the leg's points go through FK and the fit's rigid transform; the error (mm) is the mean distance of
the hidden leg's points to the truth. ``true`` bounds what any conditional of the hidden leaf can reach
on this body fit (the rest: the spine's and the global rotation's errors, levered by the leg).

``--decompose`` splits what ``true`` leaves (the fitted body's share) by putting, one at a time, more of
the truth on the fitted body beside the true leg: the rigid transform (``+transform``: the exact
heading-frame -> camera transform of the ground truth), the root height (``+height``), the hip's
rotation relative to the heading (``+hips``), the spine's two joints (``+spine``; front legs hang from
them), and their combinations; and geometrically: the hidden leg's points hung from the fitted body's
attachment joint (the leg's first joint's parent: ``Hips`` for a back leg, ``Spine1`` for a front leg)
with the true attachment position (``attach_pos``) or the true camera-space attachment orientation
(``attach_rot``); with both true the error is that of the bone lengths alone. It also prints the
attachment's position error (mm) and orientation error (degrees).

Example::

    python bench/bench_hidden_leg_bound.py --model $M --clips ../shared/data/mann-dog/test \\
        --train-clips ../shared/data/mann-dog/train --every 20 --noise default
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_hidden_leg import LEGS, Regressors, features, fk_points

from estimators.alignment import kabsch, weighted_centroid, yaw_align, yaw_align_pairs, yaw_rotation
from estimators.dog import DogModel, read_motions
from estimators.evaluate import _seed, subsample_clips
from estimators.fitting import fit_to_joints
from estimators.simulate import NoiseModel, point_parts, simulate_network
from skeleton import forward_kinematics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--clips", required=True)
    p.add_argument("--train-clips", required=True)
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", default="default", help="preset name or NoiseModel fields as JSON")
    p.add_argument("--fit-options", default="{}", help="FitOptions fields as JSON")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--decompose", action="store_true", help="split the fitted body's share (see above)")
    p.add_argument("--no-regressors", action="store_true", help="skip the k-NN / ridge / mean rows")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    dm = DogModel.load(a.model)
    lay, sk = dm.layout, dm.skeleton
    noise = NoiseModel(**json.loads(a.noise)) if a.noise.lstrip().startswith("{") else a.noise
    frames = subsample_clips(read_motions([a.clips]), a.every)
    pp = point_parts(lay.parts, sk.names, sk.end_site_parents)
    Ytrue = np.concatenate([lay.to_features(m)[0] for m in frames])
    sims = [simulate_network(m.positions(include_end_sites=True), pp, noise, seed=_seed(a.seed, i))
            for i, m in enumerate(frames)]
    X = np.concatenate([s.joints for s in sims])
    C = np.concatenate([s.confidence for s in sims])
    G = np.concatenate([s.truth for s in sims])
    O = np.concatenate([s.occluded for s in sims])
    res = fit_to_joints(dm, X, C, **json.loads(a.fit_options))
    print(f"{X.shape[0]} frames; fit (hypotheses' mean, as the harness scores it): occluded "
          f"{np.linalg.norm(res.joints - G, axis=-1)[O].mean() * 1000:.1f}, visible "
          f"{np.linalg.norm(res.joints - G, axis=-1)[~O].mean() * 1000:.1f} mm")
    errs = bound_errors(dm, res, Ytrue, G, O, pp, None if a.no_regressors else [a.train_clips], a.decompose,
                        (X, res.weights))
    n = sum(len(v) for v in errs.get("fit", []))
    print(f"hidden-leg points of frames with a wholly hidden leg ({n} points; mm, *_deg: degrees per frame):")
    legs = [leg for leg in LEGS if O[:, np.asarray(pp) == leg].all(1).any()]
    print(f"  {'leg from':<30} {'all':>6} " + " ".join(f"{leg.split('_')[0][0]}{leg.split('_')[1][0]:<5}"
                                                       for leg in legs))
    for name, v in errs.items():
        scale = 1.0 if name.endswith("_deg") else 1000.0
        per = " ".join(f"{x.mean() * scale:6.1f}" for x in v)
        print(f"  {name:<30} {np.concatenate(v).mean() * scale:6.1f} {per}")
    return 0


#: the truth put on the fitted body beside the true leg (``--decompose``): name -> (transform, columns)
def _substitutions(layout: Any) -> dict[str, tuple[bool, list[tuple[int, int]]]]:
    h = layout.height_column
    hips = layout.joint_columns["Hips"]
    spine = (layout.joint_columns["Spine"][0], layout.joint_columns["Spine1"][1])
    return {
        "+transform": (True, []),
        "+height": (False, [(h, h + 1)]),
        "+hips": (False, [hips]),
        "+spine": (False, [spine]),
        "+hips+height": (False, [(h, h + 1), hips]),
        "+transform+hips+height": (True, [(h, h + 1), hips]),
        "+transform+hips+height+spine": (True, [(h, h + 1), hips, spine]),
    }


def _points(layout: Any, Y: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-space points ``(B, J + E, 3)`` and global joint rotations ``(B, J, 3, 3)`` of rows ``Y``
    placed by ``(R, t)`` (B, 3, 3), (B, 3)."""
    with torch.no_grad():
        Rl, root = layout.from_features(torch.as_tensor(Y, dtype=torch.float64))
        pts, glob = forward_kinematics(layout.skeleton, Rl, root, include_end_sites=True,
                                       return_global_rotations=True)
    return pts.numpy() @ np.swapaxes(R, -1, -2) + t[:, None], R[:, None] @ glob.numpy()


def _true_transform(layout: Any, Ytrue: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The exact rigid transform (B, 3, 3), (B, 3) of the true rows' heading frame to the camera."""
    with torch.no_grad():
        Rl, root = layout.from_features(torch.as_tensor(Ytrue, dtype=torch.float64))
        q = forward_kinematics(layout.skeleton, Rl, root, include_end_sites=True)[:, :G.shape[1]]
        Gt = torch.as_tensor(G)
        R, t = kabsch(Gt, torch.ones(Gt.shape[:2], dtype=Gt.dtype), q)
    return R.numpy(), t.numpy()


def joint_knn(a: np.ndarray, w: np.ndarray, Q: np.ndarray, k: int) -> np.ndarray:
    """``(B, P, 3)``: the ``k`` training poses ``Q`` (N, P, 3; model frame, up +y) nearest to frames ``a``
    (B, P, 3; camera, up +y) after a closed-form yaw + translation alignment on the points of weight ``w``
    (B, P) > 0, aligned and averaged with weights ``1 / rms`` (every point, the unweighted ones too)."""
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    at, wt, Qt = (torch.as_tensor(v, dtype=torch.float64) for v in (a, w, Q))
    out = []
    for i in range(0, at.shape[0], 64):
        ab, wb = at[i:i + 64], wt[i:i + 64]
        E, _, _ = yaw_align(ab, wb, Qt, u, angles=False)
        idx = torch.topk(E, k, dim=1, largest=False).indices  # (b, k)
        q = Qt[idx]  # (b, k, P, 3)
        ar, wr = ab[:, None].expand_as(q), wb[:, None].expand(-1, k, -1)
        Ek, th, a0 = yaw_align_pairs(ar, wr, q, u)
        R = yaw_rotation(th, u, torch.eye(3, dtype=torch.float64))
        t = a0 - (R @ weighted_centroid(q, wr)[..., None])[..., 0]
        al = q @ R.transpose(-1, -2) + t[..., None, :]
        wk = 1.0 / (Ek / wr.sum(-1).clamp_min(1e-12)).sqrt().clamp_min(1e-6)
        out.append(((wk / wk.sum(1, keepdim=True))[..., None, None] * al).sum(1))
    return torch.cat(out).numpy()


def _angle_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    c = (np.trace(np.swapaxes(A, -1, -2) @ B, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def bound_errors(dm: Any, res: Any, Ytrue: np.ndarray, G: np.ndarray, O: np.ndarray, pp: np.ndarray,
                 train_clips: list[str] | None, decompose: bool, res_data: tuple[np.ndarray, np.ndarray],
                 ) -> dict[str, list[np.ndarray]]:
    """Per prediction name, the hidden leg's point errors (m; ``*_deg``: degrees per frame) of the frames
    where a leg has no visible point, one array per leg."""
    lay, sk = dm.layout, dm.skeleton
    parts = np.asarray(pp)
    P = G.shape[1]
    Yf = res.features
    Ytr = features(lay, read_motions(train_clips), 2) if train_clips else None
    Rt, tt = _true_transform(lay, Ytrue, G) if decompose else (None, None)
    subs = _substitutions(lay) if decompose else {}
    Ptr = None
    if Ytr is not None and decompose:
        Ptr = fk_points(lay, Ytr)[:, :P]
    X, W = res_data
    errs: dict[str, list[np.ndarray]] = {}
    for leg in LEGS:
        s, e = lay.part_columns[leg]
        rows = np.where(O[:, parts == leg].all(1))[0]
        if rows.size == 0:
            continue
        preds = {"fit": Yf[rows, s:e], "true": Ytrue[rows, s:e]}
        if Ytr is not None:
            h = np.zeros(lay.num_columns, dtype=bool)
            h[s:e] = True
            reg = Regressors(Ytr, h, k=10, ridge=1.0, pca_dim=27)
            pf, pt = reg.predict(Yf[rows]), reg.predict(Ytrue[rows])
            preds.update(knn_true=pt["knn"], knn_fit=pf["knn"], ridge_fit=pf["ridge"], mean=pf["mean"])
        mask = O[rows]
        Rf, tf = res.rotation[rows], res.translation[rows]
        for name, leg_cols in preds.items():
            Y = Yf[rows].copy()
            Y[:, s:e] = leg_cols
            cam, _ = _points(lay, Y, Rf, tf)
            errs.setdefault(name, []).append(np.linalg.norm(cam[:, :P] - G[rows], axis=-1)[mask])
        if not decompose:
            continue
        base = Yf[rows].copy()
        base[:, s:e] = Ytrue[rows, s:e]
        for name, (transform, cols) in subs.items():
            Y = base.copy()
            for a, b in cols:
                Y[:, a:b] = Ytrue[rows, a:b]
            R, t = (Rt[rows], tt[rows]) if transform else (Rf, tf)
            cam, _ = _points(lay, Y, R, t)
            errs.setdefault(name, []).append(np.linalg.norm(cam[:, :P] - G[rows], axis=-1)[mask])
        # geometry: the leg hung from its attachment joint, position and orientation fitted or true
        att = int(sk.parents[sk.index(lay.parts[leg][0])])
        cf, gf = _points(lay, base, Rf, tf)
        ct, gt = _points(lay, Ytrue[rows], Rt[rows], tt[rows])
        lf = np.einsum("bji,bpj->bpi", gf[:, att], cf - cf[:, att:att + 1])  # leg in the attachment's frame
        for name, pos, rot in (("attach_pos", ct, gf), ("attach_rot", cf, gt), ("attach_pos+rot", ct, gt)):
            cam = pos[:, att:att + 1] + np.einsum("bij,bpj->bpi", rot[:, att], lf)
            errs.setdefault(name, []).append(np.linalg.norm(cam[:, :P] - G[rows], axis=-1)[mask])
        if Ptr is not None:  # joint-space k-NN: training poses yaw-aligned to the frame's other points
            L = np.where(parts == leg)[0]
            for name, pts, wts in (("jknn_obs", X, W), ("jknn_fit", res.map_joints, None)):
                w = (wts[rows] if wts is not None else np.ones((rows.size, P))).copy()
                w[:, L] = 0.0
                w[O[rows]] = 0.0 if wts is None else w[O[rows]]
                pred = joint_knn(np.nan_to_num(pts[rows]), w, Ptr, k=10)
                errs.setdefault(name, []).append(np.linalg.norm(pred - G[rows], axis=-1)[mask])
        errs.setdefault("attach_pos_err", []).append(np.linalg.norm(cf[:, att] - ct[:, att], axis=-1))
        errs.setdefault("attach_rot_deg", []).append(_angle_deg(gf[:, att], gt[:, att]))
        errs.setdefault("root_rot_deg", []).append(_angle_deg(gf[:, 0], gt[:, 0]))
    return errs

if __name__ == "__main__":
    sys.exit(main())
