"""Hidden-leg prediction in feature space: each leg's columns hidden in turn, the rest of the pose true.

For every scored frame (every ``--every``-th frame of ``--clips``) and every leg, the leg's feature columns
are predicted from the other columns by

- each trained model given with ``--model NAME=PATH`` (an H-GPLVM tree or a flat GPLVM):
  :meth:`hgplvm.HGPLVM.project` with the leg's columns masked (``NAME``), and as diagnostics
  ``NAME:full`` (nothing masked: what the model can represent of the leg) and ``NAME:leg`` (only the
  leg's own columns observed: the leaf's reconstruction of its own data); with ``--mode`` also
  ``NAME:mode``, projected with ``missing="mode"`` (joint MAP over latents and the hidden columns);
- ``pca``: the Gaussian conditional of probabilistic PCA (``--pca-dim`` components) of the regressors'
  training frames;
- ``knn``: k nearest neighbours (``--k``, weights 1 / distance) on the standardised visible columns;
  ``nn``: the nearest one;
- ``ridge``: a ridge regression from the standardised visible columns to the hidden ones (``--ridge``,
  the penalty per standardised column); ``mean``: the training mean of the leg's columns;
- with ``--diagnostics`` also ``knn@model_frames`` and ``ridge@model_frames``: the same regressors on the
  first model's own training frames (how much of a gap is the number of frames).

The regressors (pca, knn, nn, ridge) are trained for exactly this task on every ``--train-every``-th frame
of ``--train-clips``: the practical upper bound. The predicted leg replaces the true leg's columns, the
pose goes through forward kinematics (heading frame, true root height) and the error is the mean
Euclidean distance (mm) over the leg's joints and end sites, averaged over frames and legs.

Example (validation split of bench/RESULTS.md: training clips 4, 13, 22, 31 held out)::

    python bench/bench_hidden_leg.py --clips VALCLIPS --train-clips VALTRAIN --model tree=$M --model flat=$F
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from estimators.dog import DogModel, read_motions
from skeleton import forward_kinematics

LEGS = ("back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg")


def leg_points(layout: Any, leg: str) -> np.ndarray:
    """Indices into FK's ``(J + E)`` points of a leg's joints and of the end sites below them."""
    sk = layout.skeleton
    joints = [sk.index(n) for n in layout.parts[leg]]
    ends = [sk.num_joints + e for e, p in enumerate(sk.end_site_parents) if int(p) in set(joints)]
    return np.array(joints + ends, dtype=np.int64)


def fk_points(layout: Any, Y: np.ndarray) -> np.ndarray:
    """``(B, J + E, 3)`` heading-frame points (metres) of feature rows ``Y`` (B, D)."""
    with torch.no_grad():
        R, t = layout.from_features(torch.as_tensor(Y, dtype=torch.float64))
        return forward_kinematics(layout.skeleton, R, t, include_end_sites=True).numpy()


def features(layout: Any, motions: list[Any], every: int) -> np.ndarray:
    return np.concatenate([layout.to_features(m.subsample(every))[0] for m in motions])


class Regressors:
    """The direct regressors of one hidden column block, trained on standardised features."""

    def __init__(self, Y: np.ndarray, hidden: np.ndarray, *, k: int, ridge: float, pca_dim: int) -> None:
        self.mu, self.sd = Y.mean(0), Y.std(0).clip(1e-9)
        Z = (Y - self.mu) / self.sd
        self.h = hidden
        self.v = ~hidden
        self.Zv = torch.as_tensor(Z[:, self.v])
        self.Zh = torch.as_tensor(Z[:, self.h])
        self.k = k
        # ridge on the visible columns (plus the intercept the centring gives)
        A = self.Zv.T @ self.Zv + ridge * torch.eye(self.Zv.shape[1], dtype=torch.float64)
        self.W = torch.linalg.solve(A, self.Zv.T @ self.Zh)
        # probabilistic PCA: C = U diag(l - s2) U^T + s2 I, conditional mean of hidden given visible
        N, D = Z.shape
        _, S, Vt = np.linalg.svd(Z, full_matrices=False)
        lam = S**2 / (N - 1)
        s2 = lam[pca_dim:].mean()
        U = Vt[:pca_dim].T
        C = (U * (lam[:pca_dim] - s2)) @ U.T + s2 * np.eye(D)
        self.P = torch.as_tensor(np.linalg.solve(C[np.ix_(self.v, self.v)], C[np.ix_(self.v, self.h)]))

    def predict(self, Y: np.ndarray) -> dict[str, np.ndarray]:
        Z = torch.as_tensor((Y - self.mu) / self.sd)
        zv = Z[:, self.v]
        d2 = (zv**2).sum(1, keepdim=True) - 2 * zv @ self.Zv.T + (self.Zv**2).sum(1)[None]
        d, idx = torch.topk(d2.clamp_min(0), self.k, dim=1, largest=False)
        w = 1.0 / d.sqrt().clamp_min(1e-9)
        w = w / w.sum(1, keepdim=True)
        out = {
            "knn": (w[..., None] * self.Zh[idx]).sum(1),
            "nn": self.Zh[idx[:, 0]],
            "ridge": zv @ self.W,
            "pca": zv @ self.P,
            "mean": torch.zeros_like(zv[:, :1]).expand(-1, self.Zh.shape[1]),
        }
        sdh, muh = self.sd[self.h], self.mu[self.h]
        return {name: z.numpy() * sdh + muh for name, z in out.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clips", required=True, nargs="+", help="scored BVH clips (files or folders)")
    p.add_argument("--train-clips", required=True, nargs="+", help="the regressors' training clips")
    p.add_argument("--model", action="append", default=[], help="NAME=PATH of a trained model (repeatable)")
    p.add_argument("--every", type=int, default=20, help="score every k-th frame of --clips")
    p.add_argument("--train-every", type=int, default=2, help="regressors: every k-th training frame")
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--ridge", type=float, default=1.0)
    p.add_argument("--pca-dim", type=int, default=27)
    p.add_argument("--starts", type=int, default=4, help="HGPLVM.project starts")
    p.add_argument("--max-iter", type=int, default=100, help="HGPLVM.project L-BFGS iterations")
    p.add_argument("--diagnostics", action="store_true", help="also NAME:full and NAME:leg")
    p.add_argument("--mode", action="store_true", help="also NAME:mode, projected with missing='mode'")
    p.add_argument("--conditional", action="store_true",
                   help="also NAME:cond (missing='conditional') and NAME:cmean@BW (its latents, each hidden leaf "
                        "refitted to the conditional mean at bandwidth BW of --cmean-bandwidths)")
    p.add_argument("--cond-bandwidth", type=float, default=2.0, help="LeafConditional bandwidth of NAME:cond")
    p.add_argument("--cond-neighbours", type=int, default=None, help="LeafConditional neighbours")
    p.add_argument("--cond-weights", default="latents", choices=("latents", "features"))
    p.add_argument("--cond-adaptive", action="store_true", help="LeafConditional adaptive (with --cond-neighbours)")
    p.add_argument("--cmean-bandwidths", default="2", help="comma-separated bandwidths for NAME:cmean")
    p.add_argument("--cmean-weights", default=None, help="comma-separated LeafConditional weights for NAME:cmean "
                   "(default: --cond-weights); 'features' runs with --cmean-neighbours and adaptive widths")
    p.add_argument("--cmean-neighbours", type=int, default=10)
    p.add_argument("--no-base", action="store_true", help="skip NAME itself (the marginal projection)")
    p.add_argument("--default-projection", action="store_true", help="with --direct: also NAME:default")
    p.add_argument("--direct", action="store_true",
                   help="also NAME:direct, the hidden columns that HGPLVM.project's default (missing=None: "
                        "'conditional_mean' with DEFAULT_CONDITIONAL) returns: the particle conditional's "
                        "predictive mean with weights from the observed columns, computed without the projection "
                        "(those columns do not depend on its latents), and NAME:default, project() itself")
    p.add_argument("--json", default=None, help="write the per-leg figures here")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    models = {}
    for item in a.model:
        name, _, path = item.partition("=")
        if not path:
            raise SystemExit(f"--model needs NAME=PATH, got {item!r}")
        models[name] = DogModel.load(path)
    layout = next(iter(models.values())).layout if models else None
    test = read_motions(a.clips)
    train = read_motions(a.train_clips)
    if layout is None:
        from estimators.dog import parts_for_skeleton
        from skeleton.features import FeatureLayout

        layout = FeatureLayout.for_skeleton(train[0].skeleton, parts_for_skeleton(train[0].skeleton),
                                            representation="sixd", ignore_joint_translations=True)
    Yt = features(layout, test, a.every)
    Ytr = features(layout, train, a.train_every)
    true_pts = fk_points(layout, Yt)
    print(f"scored: {Yt.shape[0]} frames of {len(test)} clips (every {a.every}); regressors: "
          f"{Ytr.shape[0]} frames of {len(train)} clips (every {a.train_every})", flush=True)

    results: dict[str, dict[str, float]] = {}
    seconds: dict[str, float] = {}

    def score(name: str, leg: str, Yleg: np.ndarray) -> None:
        s, e = layout.part_columns[leg]
        Y = Yt.copy()
        Y[:, s:e] = Yleg
        pts = leg_points(layout, leg)
        err = np.linalg.norm(fk_points(layout, Y)[:, pts] - true_pts[:, pts], axis=-1).mean() * 1000
        results.setdefault(name, {})[leg] = float(err)
        print(f"    {leg:<16} {name:<22} {err:6.1f} mm", flush=True)

    for leg in LEGS:
        s, e = layout.part_columns[leg]
        hidden = np.zeros(layout.num_columns, dtype=bool)
        hidden[s:e] = True
        t0 = time.perf_counter()
        reg = Regressors(Ytr, hidden, k=a.k, ridge=a.ridge, pca_dim=a.pca_dim)
        for name, Yh in reg.predict(Yt).items():
            score(name, leg, Yh)
        seconds["regressors"] = seconds.get("regressors", 0.0) + time.perf_counter() - t0
        if models and a.diagnostics:
            # the same regressors on the first model's own training frames: data size vs model
            own = next(iter(models.values())).training_features().numpy()
            small = Regressors(own, hidden, k=a.k, ridge=a.ridge, pca_dim=a.pca_dim).predict(Yt)
            for name in ("knn", "ridge"):
                score(f"{name}@model_frames", leg, small[name])
        for mname, dm in models.items():
            if a.direct and len(dm.prior.spec.leaves) > 1:
                from hgplvm.conditional import LeafConditional
                from hgplvm.projection import DEFAULT_CONDITIONAL

                t0 = time.perf_counter()
                cond = LeafConditional(dm.prior, **DEFAULT_CONDITIONAL)
                k = list(dm.prior.spec.leaves).index(leg)
                hid = torch.zeros(Yt.shape[0], len(cond.leaves), dtype=torch.bool)
                hid[:, k] = True
                mk = torch.as_tensor(~hidden)[None].expand(Yt.shape[0], -1)
                Yn = torch.where(mk, (torch.as_tensor(Yt) - dm.prior.Y_mean) / dm.prior.Y_scale, torch.zeros(()))
                lat0 = {leaf: torch.zeros(Yt.shape[0], dm.prior.node(leaf).latent_dim, dtype=torch.float64)
                        for leaf in cond.leaves}  # not used with observed weights
                with torch.no_grad():
                    tmean = cond.expectation(cond.training_means(leg), lat0, hid, (Yn, mk))
                cols = dm.prior.leaf_columns(leg)
                Yd = Yt.copy()
                Yd[:, cols.numpy()] = (tmean * dm.prior.Y_scale[cols] + dm.prior.Y_mean[cols]).numpy()
                score(f"{mname}:direct", leg, Yd[:, s:e])
                seconds[f"{mname}:direct"] = seconds.get(f"{mname}:direct", 0.0) + time.perf_counter() - t0
            variants = {} if a.no_base else {mname: (~hidden, "marginal")}
            if a.direct and a.default_projection:
                variants[mname + ":default"] = (~hidden, None)
            if a.mode:
                variants[mname + ":mode"] = (~hidden, "mode")
            if a.conditional and len(dm.prior.spec.leaves) > 1:
                variants[mname + ":cond"] = (~hidden, "conditional")
            if a.diagnostics:
                variants[mname + ":full"] = (np.ones_like(hidden), "marginal")
                variants[mname + ":leg"] = (hidden, "marginal")
            for vname, (mask, missing) in variants.items():
                t0 = time.perf_counter()
                kw = {}
                if missing == "conditional":
                    kw["conditional"] = {"bandwidth": a.cond_bandwidth, "neighbours": a.cond_neighbours,
                                         "weights": a.cond_weights, "adaptive": a.cond_adaptive}
                proj = dm.prior.project(Yt, torch.as_tensor(mask), starts=a.starts, max_iter=a.max_iter,
                                        missing=missing, **kw)
                score(vname, leg, proj.mean[:, s:e].detach().numpy())
                seconds[vname] = seconds.get(vname, 0.0) + time.perf_counter() - t0
                if missing == "conditional":
                    from hgplvm.conditional import LeafConditional
                    from hgplvm.projection import _conditional_mean

                    m = torch.as_tensor(mask)[None].expand(Yt.shape[0], -1)
                    kinds = (a.cmean_weights or a.cond_weights).split(",")
                    for wk, bw in [(w, float(b)) for w in kinds for b in a.cmean_bandwidths.split(",")]:
                        t1 = time.perf_counter()
                        if wk in ("features", "data"):
                            cond = LeafConditional(dm.prior, bandwidth=bw, neighbours=a.cmean_neighbours,
                                                   weights="features", adaptive=True)
                        else:
                            cond = LeafConditional(dm.prior, bandwidth=bw, neighbours=a.cond_neighbours,
                                                   weights=wk, adaptive=a.cond_adaptive)
                        Yn = (torch.as_tensor(Yt) - dm.prior.Y_mean) / dm.prior.Y_scale
                        Yn = torch.where(m, Yn, torch.zeros_like(Yn))
                        lat = _conditional_mean(dm.prior, cond, proj.latents, m, Yn if wk == "data" else None)
                        with torch.no_grad():
                            mean, _ = dm.prior.decode_latents(lat, with_var=False)
                        name = f"{mname}:cmean{dict(features='F', data='D').get(wk, '')}@{bw:g}"
                        score(name, leg, mean[:, s:e].numpy())
                        if wk in ("features", "data"):  # the mixture's predictive mean itself, no refit
                            k = list(dm.prior.spec.leaves).index(leg)
                            hid = torch.zeros(Yt.shape[0], len(cond.leaves), dtype=torch.bool)
                            hid[:, k] = True
                            with torch.no_grad():
                                t = cond.expectation(cond.training_means(leg), proj.latents, hid,
                                                     (Yn, m) if wk == "data" else None)
                            cols = dm.prior.leaf_columns(leg)
                            direct = mean.clone()
                            direct[:, cols] = t * dm.prior.Y_scale[cols] + dm.prior.Y_mean[cols]
                            score(name.replace("@", "+@"), leg, direct[:, s:e].numpy())
                        seconds[name] = seconds.get(name, 0.0) + seconds[vname] / 1e9 + time.perf_counter() - t1

    short = {"back_left_leg": "bL", "front_left_leg": "fL", "back_right_leg": "bR", "front_right_leg": "fR"}
    print(f"\n{'method':<22}{'mean':>7}" + "".join(f"{short[leg]:>7}" for leg in LEGS) + f"{'s':>8}")
    for name, per in results.items():
        mean = float(np.mean([per[leg] for leg in LEGS]))
        per["mean"] = mean
        t = seconds.get(name, seconds.get("regressors", 0.0) if name in ("knn", "nn", "ridge", "pca", "mean") else 0.0)
        print(f"{name:<22}{mean:7.1f}" + "".join(f"{per[leg]:7.1f}" for leg in LEGS) + f"{t:8.1f}")
    print("(mm: mean over the leg's joints and end sites and the scored frames; s: seconds for all legs)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"args": vars(a), "frames": int(Yt.shape[0]),
                                            "train_frames": int(Ytr.shape[0]), "mm": results,
                                            "seconds": seconds}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
