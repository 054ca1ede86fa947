"""Train the 9-node dog tree with sparse nodes on about 45k frames: time, peak memory, and a check of the result.

Data: the 34 MANN *training* clips (60 fps, 72,360 frames; the test clips are never read), ``--frames``
(default 45,000) frames spread evenly over them (about every 1.6th frame), features of
:class:`skeleton.features.FeatureLayout` (6-D rotations, 127 columns). This is a scale demonstration, not an
evaluation model. Every node of the tree (RGBD-Dog Fig. 14) is a sparse node (VFE, ``--M`` inducing inputs,
k-means initialised, trained). The exact tree is out of reach at this size: one 45k x 45k float64 matrix is
16.2 GB, and a node needs several.

Prints: the model size, initialisation time, seconds per objective + gradient evaluation, the training
curve (every ``--report`` steps), training time, peak resident memory (``resource.getrusage``, the process's
high-water mark, which includes the data and Python), the reconstruction of 500 held-out frames (the frames
spread over the frames that are not training frames) by projection, and a save / load round trip.

Run: ``python bench/bench_scale.py [--frames 45000] [--M 100] [--iters 100] [--max-time 5400] [--threads 1]``
(a dry run: ``--frames 4000 --iters 5``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_sparse import (
    DogData,
    dog_spec,
    eval_grad_seconds,
    even_rows,
    held_out_rows,
    load_dog_features,
    peak_rss_gib,
    sync,
)
from hgplvm import HGPLVM


def train_dog_tree(data: DogData, frames: int, *, M: int = 100, q: int = 3, method: str = "vfe", iters: int = 100,
                   max_time: float | None = None, report: int = 10, queries: int = 500, device: Any = "cpu",
                   dtype: torch.dtype = torch.float64, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Build, train and check the sparse dog tree on ``frames`` evenly spread frames; returns the figures."""
    dev = torch.device(device)
    total = data.Y.shape[0]
    rows = even_rows(total, frames)
    log(f"training on {rows.size} of {total} frames (every {total / rows.size:.2f}th frame); "
        f"RSS so far {peak_rss_gib():.2f} GiB")
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    sync(dev)
    t = time.perf_counter()
    model = HGPLVM(dog_spec(data.part_columns, q, M), data.Y[rows], sequences=data.sequences[rows],
                   device=dev, dtype=dtype, sparse_method=method)
    sync(dev)
    out: dict[str, Any] = {"frames": int(rows.size), "M": M, "t_init": time.perf_counter() - t}
    n_params = sum(p.numel() for p in model.parameters())
    log(f"model: 9-node dog tree, every node sparse ({method}, M = {M}, q = {q}); "
        f"{n_params} parameters; PCA + k-means initialisation {out['t_init']:.1f} s")
    out["t_eval"] = eval_grad_seconds(model, reps=1)
    log(f"one objective + gradient evaluation: {out['t_eval']:.2f} s (chunk size {model.nodes['root'].chunk_size} rows)")

    with torch.no_grad():
        f0 = float(model.log_joint())
    log(f"start: log joint {f0:.6g} total, {f0 / rows.size:.4f} per frame")
    t = time.perf_counter()
    last = None
    for st in model.iter_fit(max_iter=iters, max_time=max_time, tol=0.0, gtol=0.0):
        last = st
        if st.step % report == 0 or st.status != "running":
            log(f"  step {st.step:>4}  log joint/frame {st.per_frame:.4f}  evaluations {st.evaluations:>4}  "
                f"elapsed {st.elapsed:7.0f} s  RSS peak {peak_rss_gib():.2f} GiB")
    sync(dev)
    t_train = time.perf_counter() - t
    assert last is not None
    out.update(t_train=t_train, steps=last.step, evaluations=last.evaluations, status=last.status,
               f0=f0 / rows.size, f=last.per_frame, rss_gib=peak_rss_gib())
    log(f"training: {last.step} L-BFGS steps, {last.evaluations} evaluations, {t_train:.0f} s "
        f"({t_train / max(last.step, 1):.1f} s/step), status {last.status}; "
        f"log joint/frame {f0 / rows.size:.4f} -> {last.per_frame:.4f}")
    log(f"peak resident memory (whole process): {peak_rss_gib():.2f} GiB")
    if dev.type == "cuda":
        out["cuda_peak_gib"] = torch.cuda.max_memory_allocated(dev) / 2**30
        log(f"peak CUDA memory allocated: {out['cuda_peak_gib']:.2f} GiB")

    # held-out frames: spread over the frames that are not training frames
    qrows = held_out_rows(total, rows, queries)
    Yq = torch.as_tensor(data.Y[qrows], dtype=dtype, device=dev)
    sync(dev)
    t = time.perf_counter()
    proj = model.project(Yq, starts=4, max_iter=50)
    sync(dev)
    t_proj = time.perf_counter() - t
    out["project_rmse"] = float((proj.mean - Yq).pow(2).mean().sqrt())
    base = float((Yq - model.Y_mean).pow(2).mean().sqrt())
    log(f"projection of {qrows.size} held-out frames: {t_proj:.1f} s ({qrows.size / t_proj:.0f} frames/s), "
        f"feature RMSE {out['project_rmse']:.4f} (the training mean pose: {base:.4f})")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dog_tree.safetensors"
        model.save(path)
        back = HGPLVM.load(path, device=dev)
        with torch.no_grad():
            a, b = float(model.log_joint()), float(back.log_joint())
        log(f"save/load: {path.stat().st_size / 2**20:.1f} MiB file; log joint after loading equal: {a == b}")
    log(f"peak resident memory at the end (whole process): {peak_rss_gib():.2f} GiB")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=45000)
    ap.add_argument("--M", type=int, default=100, help="inducing inputs per node")
    ap.add_argument("--q", type=int, default=3)
    ap.add_argument("--method", default="vfe", choices=("vfe", "dtc", "fitc"))
    ap.add_argument("--iters", type=int, default=100, help="L-BFGS steps")
    ap.add_argument("--max-time", type=float, default=5400.0, help="training wall-clock budget (s)")
    ap.add_argument("--report", type=int, default=10)
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--data", default="mann", choices=("mann", "gaits"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
    t0 = time.perf_counter()
    data = load_dog_features(args.data)
    print(f"data: {data.description}; read + features {time.perf_counter() - t0:.1f} s")
    print(f"torch {torch.__version__}, {args.threads} thread(s), device {args.device}, {args.dtype}")
    if torch.device(args.device).type == "cuda":
        print(f"card: {torch.cuda.get_device_name(torch.device(args.device))}")
    train_dog_tree(data, args.frames, M=args.M, q=args.q, method=args.method, iters=args.iters,
                   max_time=args.max_time, report=args.report, queries=args.queries, device=args.device,
                   dtype=getattr(torch, args.dtype), log=lambda s: print(s, flush=True))


if __name__ == "__main__":
    main()
