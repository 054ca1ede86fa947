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

Example::

    python bench/bench_hidden_leg_bound.py --model $M --clips ../shared/data/mann-dog/test \\
        --train-clips ../shared/data/mann-dog/train --every 20 --noise default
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
    Ytr = features(lay, read_motions([a.train_clips]), 2)
    print(f"{X.shape[0]} frames; fit (hypotheses' mean, as the harness scores it): occluded "
          f"{np.linalg.norm(res.joints - G, axis=-1)[O].mean() * 1000:.1f}, visible "
          f"{np.linalg.norm(res.joints - G, axis=-1)[~O].mean() * 1000:.1f} mm")
    parts = np.asarray(pp)
    Yf = res.features
    errs: dict[str, list[np.ndarray]] = {}
    for leg in LEGS:
        s, e = lay.part_columns[leg]
        rows = np.where(O[:, parts == leg].all(1))[0]
        if rows.size == 0:
            continue
        h = np.zeros(lay.num_columns, dtype=bool)
        h[s:e] = True
        reg = Regressors(Ytr, h, k=10, ridge=1.0, pca_dim=27)
        pf, pt = reg.predict(Yf[rows]), reg.predict(Ytrue[rows])
        for name, leg_cols in (("fit", Yf[rows, s:e]), ("true", Ytrue[rows, s:e]), ("knn_true", pt["knn"]),
                               ("knn_fit", pf["knn"]), ("ridge_fit", pf["ridge"]), ("mean", pf["mean"])):
            Y = Yf[rows].copy()
            Y[:, s:e] = leg_cols
            with torch.no_grad():
                R, t = lay.from_features(torch.as_tensor(Y, dtype=torch.float64))
                pts = forward_kinematics(sk, R, t, include_end_sites=True).numpy()[:, :G.shape[1]]
            cam = pts @ np.swapaxes(res.rotation[rows], -1, -2) + res.translation[rows][:, None]
            errs.setdefault(name, []).append(np.linalg.norm(cam - G[rows], axis=-1)[O[rows]])
    n = sum(len(v) for v in errs.get("fit", []))
    print(f"hidden-leg points of frames with a wholly hidden leg ({n} points):")
    for name, v in errs.items():
        print(f"  leg from {name:<10} {np.concatenate(v).mean() * 1000:6.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
