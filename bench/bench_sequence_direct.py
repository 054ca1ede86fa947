"""A direct temporal regressor on the sequence protocol: how well can a network that sees the frames around a
hidden leg fill it (issue #12's headroom over time)?

bench/bench_hidden_leg_noisy.py's direct MLP reads one frame; here the network reads a window of frames
around the one it predicts (``--offsets``, in frames at 30 fps; outside the 4 s window a frame is absent),
each point's camera-space position expressed in the *centre* frame's canonical frame (the dog encoder's
robust closed-form yaw-and-translation alignment of the mean training pose to the centre frame's visible
points), so the body's motion around the centre is kept. Training data: the training clips at 30 fps, cut
into 4 s chunks at random phases, each chunk through the sequence protocol's simulation
(:func:`estimators.evaluate_sequence.simulate_sequence`: per-frame noise and outliers, a leg hidden for
0.3-1.5 s about 30 % of the time) ``--draws`` times; no test clip, no GP, no skeleton. Loss: the mean point
distance (the MPJPE itself). ``--offsets 0`` is the per-frame control in the same run.

Scored exactly as :func:`estimators.evaluate_sequence.evaluate_sequence` (the same windows, the simulation
seeded by ``SeedSequence([seed, window, 7])``, per-window metrics then the mean over windows and seeds), so
its figures compare with ``bench/bench_sequence.py`` / ``hgplvm evaluate --protocol sequence`` on the same
clips and seeds. Model selection: ``--holdout`` trains on the training clips without those sorted indices
and scores the held-out ones; for the test clips it trains on every training clip::

    python bench/bench_sequence_direct.py --model $M --train-clips ../shared/data/mann-dog/train --holdout 2,6,10,14,19,23,27,31
    python bench/bench_sequence_direct.py --model $M --train-clips ../shared/data/mann-dog/train --clips ../shared/data/mann-dog/test
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_hidden_leg_noisy import Canon, split_clips

from estimators.dog import DogModel
from estimators.evaluate import write_json
from estimators.evaluate_sequence import (
    SequenceProtocol,
    acceleration_error,
    sequence_windows,
    simulate_sequence,
)
from estimators.metrics import score_frames
from estimators.simulate import point_parts

OFFSETS = "-30,-21,-15,-10,-6,-3,-1,0,1,3,6,10,15,21,30"


class Chunks:
    """Simulated chunks of consecutive frames: camera-space joints (N, P, 3; 0 where hidden), weights (N, P),
    truth (N, P, 3), each frame's chunk id and the frames' own canonical transform (R (N, 3, 3), t (N, 3))."""

    def __init__(self, X: np.ndarray, W: np.ndarray, G: np.ndarray, chunk: np.ndarray, canon: Canon) -> None:
        self.X = torch.as_tensor(np.nan_to_num(X)).float()
        self.W = torch.as_tensor(W > 0)
        self.G = torch.as_tensor(G).float()
        self.chunk = torch.as_tensor(chunk)
        Rs, ts = [], []
        for s in range(0, X.shape[0], 8192):
            _, R, t = canon(X[s:s + 8192], W[s:s + 8192])
            Rs.append(R.float())
            ts.append(t.float())
        self.R, self.t = torch.cat(Rs), torch.cat(ts)

    def batch(self, idx: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inputs (B, O, P, 3), visibility (B, O, P) and the centre's canonical truth (B, P, 3) of frames ``idx``."""
        N = self.X.shape[0]
        nb = (idx[:, None] + offsets[None]).clamp(0, N - 1)
        present = (idx[:, None] + offsets[None] >= 0) & (idx[:, None] + offsets[None] < N)
        present &= self.chunk[nb] == self.chunk[idx][:, None]
        R, t = self.R[idx], self.t[idx]
        x = torch.einsum("bopk,bkj->bopj", self.X[nb] - t[:, None, None], R)
        vis = self.W[nb] & present[..., None]
        g = (self.G[idx] - t[:, None]) @ R
        return x * vis[..., None], vis, g


class Net(torch.nn.Module):
    def __init__(self, O: int, P: int, hidden: list[int], template: torch.Tensor) -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        d = 4 * O * P
        for h in hidden:
            layers += [torch.nn.Linear(d, h), torch.nn.SiLU()]
            d = h
        layers.append(torch.nn.Linear(d, 3 * P))
        self.f = torch.nn.Sequential(*layers)
        self.register_buffer("template", template.float())
        torch.nn.init.zeros_(self.f[-1].weight)
        torch.nn.init.zeros_(self.f[-1].bias)

    def forward(self, x: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
        B, O, P, _ = x.shape
        inp = torch.cat([x.reshape(B, -1), vis.float().reshape(B, -1)], 1)
        return self.template + self.f(inp).reshape(B, P, 3)


def simulate_chunks(clips: list, pp: np.ndarray, protocol: SequenceProtocol, draws: int, rng: np.random.Generator,
                    canon: Canon) -> Chunks:
    n = int(round(protocol.window_seconds * protocol.fps))
    Xs, Ws, Gs, Cs = [], [], [], []
    cid = 0
    for _ in range(draws):
        for c in clips:
            m = c.subsample(max(1, int(round(c.fps / protocol.fps))))
            pos = m.positions(include_end_sites=True)
            s = int(rng.integers(n))  # a random phase: the first chunk is shorter
            bounds = [0] + list(range(s, pos.shape[0], n)) + [pos.shape[0]]
            for a, b in zip(bounds[:-1], bounds[1:], strict=False):
                if b - a < 3:
                    continue
                sim = simulate_sequence(pos[a:b], pp, protocol, seed=rng)
                Xs.append(sim.joints)
                Ws.append(sim.confidence)
                Gs.append(sim.truth)
                Cs.append(np.full(b - a, cid))
                cid += 1
    return Chunks(np.concatenate(Xs), np.concatenate(Ws), np.concatenate(Gs), np.concatenate(Cs), canon)


def train(net: Net, data: Chunks, offsets: torch.Tensor, steps: int, batch: int, lr: float, seed: int) -> float:
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    N = data.X.shape[0]
    for k in range(steps):
        idx = torch.randint(0, N, (batch,), generator=gen)
        x, vis, g = data.batch(idx, offsets)
        loss = (net(x, vis) - g).norm(dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (k + 1) % max(1, steps // 10) == 0:
            print(f"  step {k + 1}/{steps}: training MPJPE {1000 * loss.item():.1f} mm", flush=True)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="a dog model: only its partition (which points a leg has)")
    p.add_argument("--train-clips", required=True)
    p.add_argument("--clips", help="clips to score (default: the --holdout clips of --train-clips)")
    p.add_argument("--holdout", default="", help="sorted indices of training clips held out and scored")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--windows-per-clip", type=int, default=2)
    p.add_argument("--offsets", default=OFFSETS, help="frames around the predicted one the network reads "
                   "(comma-separated; several sets separated by ';' train one network each)")
    p.add_argument("--draws", type=int, default=4)
    p.add_argument("--hidden", default="512,512,512")
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    protocol = SequenceProtocol(windows_per_clip=a.windows_per_clip)
    train_all, scored, train_clips = split_clips(a.train_clips, a.clips, a.holdout)
    sk = train_all[0].skeleton
    pp = point_parts(DogModel.load(a.model).layout.parts, sk.names, sk.end_site_parents)
    pts = np.concatenate([c.subsample(2).positions(include_end_sites=True) for c in train_clips])
    canon0 = Canon(pts[0])
    c0, _, _ = canon0(pts, np.ones(pts.shape[:2]))
    template = c0.mean(0).numpy()
    canon = Canon(template)
    t0 = time.perf_counter()
    data = simulate_chunks(train_clips, pp, protocol, a.draws, np.random.default_rng(0), canon)
    print(f"{len(train_clips)} training clips: {data.X.shape[0]} simulated frames ({a.draws} draws) in "
          f"{time.perf_counter() - t0:.0f} s; {len(scored)} scored clips", flush=True)
    wins = sequence_windows(scored, protocol)
    truths = [w.positions(include_end_sites=True) for w in wins]
    seeds = [int(s) for s in a.seeds.split(",")]
    sims = {s: [simulate_sequence(t, pp, protocol, seed=np.random.default_rng(np.random.SeedSequence([s, i, 7])))
                for i, t in enumerate(truths)] for s in seeds}
    results: dict = {"protocol": {"windows": [w.name for w in wins], "seeds": seeds,
                                  "frames": int(sum(t.shape[0] for t in truths))},
                     "training": {"clips": [c.name for c in train_clips], "frames": int(data.X.shape[0]),
                                  "draws": a.draws, "hidden": a.hidden, "steps": a.steps, "batch": a.batch,
                                  "lr": a.lr}, "methods": {}}
    for spec in a.offsets.split(";"):
        offsets = torch.tensor([int(o) for o in spec.split(",")])
        name = f"direct_o{len(offsets)}"
        net = Net(len(offsets), pts.shape[1], [int(h) for h in a.hidden.split(",")], torch.as_tensor(template))
        secs = train(net, data, offsets, a.steps, a.batch, a.lr, 0)
        net.eval()
        per_seed, fit_secs = [], 0.0
        for s in seeds:
            rows = []
            for x in sims[s]:
                t1 = time.perf_counter()
                ch = Chunks(x.joints, x.confidence, x.truth, np.zeros(x.joints.shape[0], dtype=np.int64), canon)
                with torch.no_grad():
                    xi, vi, _ = ch.batch(torch.arange(x.joints.shape[0]), offsets)
                    c = net(xi, vi).double()
                cam = (c @ ch.R.double().transpose(1, 2) + ch.t.double()[:, None]).numpy()
                fit_secs += time.perf_counter() - t1
                sc = score_frames(cam, x.truth, visible=~x.occluded, occluded=x.occluded, parts=pp, skeleton=sk)
                sc["accel_error"] = acceleration_error(cam, x.truth)
                rows.append(sc)
            per_seed.append({k: float(np.nanmean([np.nan if r.get(k) is None else r[k] for r in rows]))
                             for k in ("mpjpe", "mpjpe_visible", "mpjpe_occluded", "pa_mpjpe", "accel_error")})
        mean = {k: float(np.mean([d[k] for d in per_seed])) for k in per_seed[0]}
        std = {k: float(np.std([d[k] for d in per_seed])) for k in per_seed[0]}
        fps = len(seeds) * results["protocol"]["frames"] / fit_secs
        results["methods"][name] = {"offsets": offsets.tolist(), "train_seconds": secs, **mean,
                                    "std_seeds": std, "per_seed": per_seed, "fps": fps}
        print(f"{name} (offsets {offsets.tolist()}; trained {secs:.0f} s): all {mean['mpjpe']:.1f} visible "
              f"{mean['mpjpe_visible']:.1f} occluded {mean['mpjpe_occluded']:.1f} +- {std['mpjpe_occluded']:.1f} "
              f"(per seed {[round(d['mpjpe_occluded'], 1) for d in per_seed]}) PA {mean['pa_mpjpe']:.1f} "
              f"accel {mean['accel_error']:.1f}, {fps:.0f} frames/s", flush=True)
    results["threads"] = a.threads
    if a.json:
        write_json(results, a.json)
    else:
        print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "per_seed"} for k, v in results["methods"].items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
