"""A direct regressor of the whole pose from the protocol's noisy, partly missing joints: how well can *any*
per-frame method fill a hidden leg at the protocol's noise (issue #18's practical bound under noise)?

bench/bench_hidden_leg.py's direct regressors (k-NN, ridge) read the *true* visible features and so bound
the clean case only. Here the regressor is trained for exactly the protocol's task: its input is what the
harness gives a method (camera-space joints with 20/20/40 mm noise, 5 % outliers, a leg missing in 30 % of
frames: :func:`estimators.simulate.simulate_network`, drawn afresh for every training pose), its output every
point of the pose, and it is trained on the training clips only (every ``--train-every``-th frame, ``--draws``
simulated network outputs each), by mean point distance (the MPJPE itself). A frame is canonicalised as the
dog encoder's input is (:meth:`estimators.dog_encoder.DogEncoder.canonicalise`: the mean training pose
aligned in yaw and translation to the visible points by the robust closed form), an MLP maps the canonical
points and their visibility to the canonical pose, and the pose goes back to the camera. A k-NN in the
same canonical space (``--knn``; training poses, visible points only, distance-weighted) is printed beside it.

Scored exactly as the harness (:func:`estimators.evaluate.evaluate_clip`'s simulation, seeded by (seed,
clip); :func:`estimators.evaluate.assemble`'s means), so its ``occluded`` column is comparable with
``hgplvm evaluate``'s on the same clips, seeds and ``--every``.

Model selection (``--holdout``): train on the training clips without the held-out sorted indices and score
those clips; for the test clips train on every training clip. Example::

    python bench/bench_hidden_leg_noisy.py --model $M --train-clips ../shared/data/mann-dog/train --holdout 2,6,10,14,19,23,27,31
    python bench/bench_hidden_leg_noisy.py --model $M --train-clips ../shared/data/mann-dog/train --clips ../shared/data/mann-dog/test
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from estimators.alignment import up_rotation
from estimators.dog import DogModel, bvh_files, read_motions
from estimators.dog_encoder import robust_yaw_align
from estimators.evaluate import Method, _seed, assemble, format_table, subsample_clips, write_json
from estimators.metrics import score_frames
from estimators.simulate import (
    NOISE_PRESETS,
    NoiseModel,
    point_parts,
    simulate_network,
    with_overrides,
)

UP = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)


def _clips(folder: str) -> list:
    fs = sorted(bvh_files(folder))  # the order of the --holdout indices (and of bench_sequence_hidden's)
    if not fs:
        raise SystemExit(f"no .bvh clips under {folder}")
    return read_motions([str(f) for f in fs])


def split_clips(train_folder: str, clips_folder: str | None, holdout: str) -> tuple[list, list, list]:
    """(every training clip, the scored clips, the training clips used): ``--clips`` scores those and trains
    on every training clip; ``--holdout`` (sorted indices) scores those training clips and trains on the rest."""
    train_all = _clips(train_folder)
    hold = [int(s) for s in holdout.split(",") if s.strip()]
    if any(not 0 <= i < len(train_all) for i in hold):
        raise SystemExit(f"--holdout indices must be in [0, {len(train_all)})")
    if clips_folder:
        if hold:
            raise SystemExit("--clips and --holdout: pick one")
        return train_all, _clips(clips_folder), train_all
    if not hold:
        raise SystemExit("give --clips or --holdout")
    return (train_all, [c for i, c in enumerate(train_all) if i in hold],
            [c for i, c in enumerate(train_all) if i not in hold])


class Canon:
    """The encoder's canonicalisation with the mean training pose as the template."""

    def __init__(self, template: np.ndarray) -> None:
        self.template = torch.as_tensor(template, dtype=torch.float64)
        self.U = up_rotation(UP)
        self.sigma = torch.full((3,), 0.015, dtype=torch.float64)

    def __call__(self, X: np.ndarray, W: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a = torch.as_tensor(np.nan_to_num(X))
        w = torch.as_tensor(W, dtype=torch.float64)
        B, P = w.shape
        Tq = self.template @ self.U.T
        R, t = robust_yaw_align(a, w, Tq.expand(B, P, 3), UP, self.sigma, "huber", 4.0)
        R = R @ self.U
        return (a - t[:, None]) @ R, R, t


def simulate_many(points: np.ndarray, pp: np.ndarray, draws: int, rng: np.random.Generator, noise: NoiseModel,
                  group: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``draws`` protocol outputs of every pose (N, P, 3): joints (M, P, 3) with NaN, weights (M, P), truth."""
    Xs, Ws, Gs = [], [], []
    for _ in range(draws):
        order = rng.permutation(points.shape[0])
        for s in range(0, len(order), group):
            sim = simulate_network(points[order[s:s + group]], pp, noise, seed=rng)
            Xs.append(sim.joints)
            Ws.append(sim.confidence)
            Gs.append(sim.truth)
    return np.concatenate(Xs), np.concatenate(Ws), np.concatenate(Gs)


def canonical_set(canon: Canon, X: np.ndarray, W: np.ndarray, G: np.ndarray) -> tuple[torch.Tensor, ...]:
    xs, gs, Rs, ts = [], [], [], []
    for s in range(0, X.shape[0], 8192):
        c, R, t = canon(X[s:s + 8192], W[s:s + 8192])
        xs.append(c.float())
        gs.append(((torch.as_tensor(G[s:s + 8192]) - t[:, None]) @ R).float())
        Rs.append(R)
        ts.append(t)
    vis = torch.as_tensor(W > 0)
    x = torch.cat(xs) * vis[..., None]
    return x, vis, torch.cat(gs), torch.cat(Rs), torch.cat(ts)


class Net(torch.nn.Module):
    def __init__(self, P: int, hidden: list[int], template: torch.Tensor) -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        d = 4 * P
        for h in hidden:
            layers += [torch.nn.Linear(d, h), torch.nn.SiLU()]
            d = h
        layers.append(torch.nn.Linear(d, 3 * P))
        self.f = torch.nn.Sequential(*layers)
        self.register_buffer("template", template.float())
        torch.nn.init.zeros_(self.f[-1].weight)
        torch.nn.init.zeros_(self.f[-1].bias)

    def forward(self, x: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
        B, P, _ = x.shape
        inp = torch.cat([x.reshape(B, -1), vis.float()], 1)
        return self.template + self.f(inp).reshape(B, P, 3)


def train(net: Net, x: torch.Tensor, vis: torch.Tensor, g: torch.Tensor, steps: int, batch: int, lr: float,
          seed: int) -> float:
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    for k in range(steps):
        idx = torch.randint(0, x.shape[0], (batch,), generator=gen)
        loss = (net(x[idx], vis[idx]) - g[idx]).norm(dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (k + 1) % max(1, steps // 10) == 0:
            print(f"  step {k + 1}/{steps}: training MPJPE {1000 * loss.item():.1f} mm", flush=True)
    return time.perf_counter() - t0


def knn_predict(lib: torch.Tensor, x: torch.Tensor, vis: torch.Tensor, k: int = 10) -> torch.Tensor:
    """Distance-weighted k-NN over library poses (L, P, 3) from the visible canonical points."""
    out = []
    for s in range(0, x.shape[0], 256):
        xs, vs = x[s:s + 256].double(), vis[s:s + 256].double()
        d2 = ((xs[:, None] - lib[None]) ** 2).sum(-1)  # (b, L, P)
        d = ((d2 * vs[:, None]).sum(-1) / vs.sum(-1, keepdim=True).clamp(min=1)).sqrt()
        dk, ik = d.topk(k, largest=False)
        w = 1.0 / dk.clamp(min=1e-6)
        w = w / w.sum(-1, keepdim=True)
        out.append((lib[ik] * w[..., None, None]).sum(1))
    return torch.cat(out).float()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="a dog model: only its partition (which points a leg has)")
    p.add_argument("--train-clips", required=True)
    p.add_argument("--clips", help="clips to score (default: the --holdout clips of --train-clips)")
    p.add_argument("--holdout", default="", help="sorted indices of training clips held out and scored")
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--train-every", type=int, default=2)
    p.add_argument("--draws", type=int, default=4)
    p.add_argument("--hidden", default="512,512,512")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--knn", action="store_true", help="also the canonical k-NN (k = 10)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--noise", default="{}", help="JSON overrides of the default noise (hgplvm evaluate's --noise), "
                   "for training and scoring alike")
    p.add_argument("--json")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    noise = with_overrides(NOISE_PRESETS["default"], **json.loads(a.noise))
    torch.manual_seed(0)
    train_all, scored, train_clips = split_clips(a.train_clips, a.clips, a.holdout)
    sk = train_all[0].skeleton
    pp = point_parts(DogModel.load(a.model).layout.parts, sk.names, sk.end_site_parents)
    pts = np.concatenate([c.subsample(a.train_every).positions(include_end_sites=True) for c in train_clips])
    print(f"{len(train_clips)} training clips, {pts.shape[0]} poses x {a.draws} draws; {len(scored)} scored clips")
    # the template: the mean pose in a common heading frame (the poses' yaw aligned to the first pose's)
    canon0 = Canon(pts[0])
    c0, _, _ = canon0(pts, np.ones(pts.shape[:2]))
    template = c0.mean(0).numpy()
    canon = Canon(template)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    X, W, G = simulate_many(pts, pp, a.draws, rng, noise)
    x, vis, g, _, _ = canonical_set(canon, X, W, G)
    print(f"simulated and canonicalised {x.shape[0]} samples in {time.perf_counter() - t0:.0f} s", flush=True)
    net = Net(pts.shape[1], [int(h) for h in a.hidden.split(",")], torch.as_tensor(template))
    secs = train(net, x, vis, g, a.steps, a.batch, a.lr, 0)
    print(f"trained in {secs:.0f} s ({a.threads} thread)")
    lib = None
    if a.knn:
        lib_canon, _, _ = canon(pts, np.ones(pts.shape[:2]))
        lib = lib_canon
    frames = subsample_clips(scored, a.every)
    seeds = [int(s) for s in a.seeds.split(",")]
    methods = [Method("direct_mlp", None, {}, "MLP: noisy canonical joints -> pose")]
    if lib is not None:
        methods.append(Method("direct_knn", None, {}, "k-NN (10) over training poses, canonical, visible points"))
    units = []
    net.eval()
    for s in seeds:
        for i, fr in enumerate(frames):
            truth = fr.positions(include_end_sites=True)
            sim = simulate_network(truth, pp, noise, seed=_seed(s, i))
            xs, vs, _, R, t = canonical_set(canon, sim.joints, sim.confidence, sim.truth)
            unit = {"seed": s, "clip": i, "frames": truth.shape[0], "points": truth.shape[1],
                    "occluded_frames": int(sim.occluded.any(1).sum()), "methods": {}}
            preds = {}
            t1 = time.perf_counter()
            with torch.no_grad():
                preds["direct_mlp"] = (net(xs, vs).double(), time.perf_counter() - t1)
            if lib is not None:
                t1 = time.perf_counter()
                preds["direct_knn"] = (knn_predict(lib, xs, vs).double(), time.perf_counter() - t1)
            for name, (c, sec) in preds.items():
                cam = (c @ R.transpose(1, 2) + t[:, None]).numpy()
                sc = score_frames(cam, sim.truth, visible=~sim.occluded, occluded=sim.occluded, parts=pp,
                                  skeleton=fr.skeleton)
                unit["methods"][name] = {"scores": sc, "seconds": sec, "flagged": 0}
            units.append(unit)
    res = assemble(methods, frames, units, every=a.every, seeds=seeds,
                   noise_name="default" if a.noise.strip() in ("", "{}") else "custom", noise=noise)
    res["training"] = {"clips": [c.name for c in train_clips], "poses": int(pts.shape[0]), "draws": a.draws,
                       "hidden": a.hidden, "steps": a.steps, "batch": a.batch, "lr": a.lr, "seconds": secs}
    print(format_table(res, parts=False))
    for m in res["methods"]:
        o = res["methods"][m]["spread"].get("mpjpe_occluded", {})
        print(f"{m}: occluded per seed {[round(v, 1) for v in o.get('per_seed', [])]}")
    if a.json:
        write_json(res, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
