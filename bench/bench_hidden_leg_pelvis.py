"""Would a prior on the pelvis's orientation help a hidden leg? The spine part's rotations from the other parts.

One protocol fit (as ``bench_hidden_leg_bound.py``: ``fit_to_joints`` with the given FitOptions on the
harness's simulated network output of seed ``--seed``); in every frame with a wholly hidden leg, the spine
part's rotation columns (``Hips``, ``Spine``, ``Spine1``: the orientation the legs hang from, relative to
the heading; the root height kept) are replaced by

- ``fitted`` (the fit's own), ``true`` (the ground truth's),
- ``knn_*`` / ``ridge_*``: bench_hidden_leg's k-NN (k = 10) / ridge regression, trained on every 2nd frame
  of ``--train-clips``, from the *other* parts' features (the hidden leg and the spine's rotations masked),
  ``*_true`` from the true features (the bound of such a conditional prior), ``*_fit`` from the fitted ones,

and the hidden leg's points (the true leg, ``leg=true``: the body's share; or the fit's own leg,
``leg=fit``) go through FK and the fit's rigid transform. Prints the hidden leg's error (mm) and the
pelvis's camera-space orientation error (degrees) per row, over all legs and per leg.

Example::

    python bench/bench_hidden_leg_pelvis.py --model $V --clips VALCLIPS --train-clips VALTRAIN --every 40
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_hidden_leg import LEGS, Regressors, features
from bench_hidden_leg_bound import _angle_deg, _points, _true_transform

from estimators.dog import DogModel, read_motions
from estimators.evaluate import _seed, subsample_clips
from estimators.fitting import fit_to_joints
from estimators.simulate import NoiseModel, point_parts, simulate_network


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--clips", required=True)
    p.add_argument("--train-clips", required=True)
    p.add_argument("--every", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", default="default", help="preset name or NoiseModel fields as JSON")
    p.add_argument("--fit-options", default="{}", help="FitOptions fields as JSON")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    dm = DogModel.load(a.model)
    lay, sk = dm.layout, dm.skeleton
    noise = NoiseModel(**json.loads(a.noise)) if a.noise.lstrip().startswith("{") else a.noise
    frames = subsample_clips(read_motions([a.clips]), a.every)
    pp = np.asarray(point_parts(lay.parts, sk.names, sk.end_site_parents))
    Ytrue = np.concatenate([lay.to_features(m)[0] for m in frames])
    sims = [simulate_network(m.positions(include_end_sites=True), pp, noise, seed=_seed(a.seed, i))
            for i, m in enumerate(frames)]
    X, C, G, O = (np.concatenate([getattr(s, k) for s in sims]) for k in ("joints", "confidence", "truth", "occluded"))
    res = fit_to_joints(dm, X, C, **json.loads(a.fit_options))
    Yf, P = res.features, G.shape[1]
    Ytr = features(lay, read_motions([a.train_clips]), 2)
    Rt, tt = _true_transform(lay, Ytrue, G)
    ss, se = lay.part_columns["spine"]
    rot = np.zeros(lay.num_columns, dtype=bool)
    rot[ss:se] = True
    rot[lay.height_column] = False  # the spine part's rotations; the height stays an input
    out: dict[str, list[np.ndarray]] = {}
    for leg in LEGS:
        s, e = lay.part_columns[leg]
        rows = np.where(O[:, pp == leg].all(1))[0]
        if rows.size == 0:
            continue
        hid = rot.copy()
        hid[s:e] = True
        reg = Regressors(Ytr, hid, k=10, ridge=1.0, pca_dim=27)
        pf, pt = reg.predict(Yf[rows]), reg.predict(Ytrue[rows])
        sel = rot[hid]  # the spine's rotation columns among the predicted ones
        spines = {"fitted": Yf[rows][:, rot], "true": Ytrue[rows][:, rot], "knn_true": pt["knn"][:, sel],
                  "knn_fit": pf["knn"][:, sel], "ridge_true": pt["ridge"][:, sel], "ridge_fit": pf["ridge"][:, sel]}
        _, gt = _points(lay, Ytrue[rows], Rt[rows], tt[rows])
        for legsrc in ("true", "fit"):
            for name, cols in spines.items():
                Y = Yf[rows].copy()
                if legsrc == "true":
                    Y[:, s:e] = Ytrue[rows, s:e]
                Y[:, rot] = cols
                cam, glob = _points(lay, Y, res.rotation[rows], res.translation[rows])
                out.setdefault(f"leg={legsrc} spine={name}", []).append(
                    np.linalg.norm(cam[:, :P] - G[rows], axis=-1)[O[rows]] * 1000.0)
                if legsrc == "true":
                    out.setdefault(f"pelvis_deg spine={name}", []).append(_angle_deg(glob[:, 0], gt[:, 0]))
    legs = [leg for leg in LEGS if O[:, pp == leg].all(1).any()]
    print(f"{X.shape[0]} frames; hidden-leg error (mm) / pelvis orientation error (deg), frames with a wholly hidden leg")
    print(f"  {'row':<30} {'all':>6} " + " ".join(f"{leg.split('_')[0][0]}{leg.split('_')[1][0]:<5}" for leg in legs))
    for name, v in out.items():
        print(f"  {name:<30} {np.concatenate(v).mean():6.1f} " + " ".join(f"{x.mean():6.1f}" for x in v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
