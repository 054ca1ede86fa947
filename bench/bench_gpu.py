"""The sparse/exact/scale benchmarks on a CUDA device, in one short run (under 10 minutes on one GPU).

Runs the functions of :mod:`bench.bench_sparse` and :mod:`bench.bench_scale` on ``--device`` (default
``cuda``) and prints the card's name first. Sections, in order (each is skipped, and says so, once the
``--budget`` in seconds is spent, so the run ends in time whatever the card):

``ratio``      the same evaluations on this machine's CPU (all its cores) and on the device, side by side:
               sparse dog tree and exact one-node GPLVM, objective + gradient, and the device/CPU ratio;
``dtype``      float32 vs float64 on the device: time per evaluation and the objective's relative change;
``exact``      exact vs sparse one-node GPLVM for N = 1k..16k (:func:`bench.bench_sparse.exact_vs_sparse`);
``scaling``    dog tree training time vs N, sparse up to 64k frames, exact up to 8k;
``throughput`` projection and decoding throughput vs the number of training frames;
``scale``      the 45k-frame sparse dog tree trained for ``--iters`` L-BFGS steps, peak CUDA memory.

Data: the MANN training clips when ``../shared/data`` (or ``HGPLVM_SHARED_DATA``) is there, else procedural
gaits (:mod:`skeleton.gaits`; say which in the results). ``--tiny`` shrinks every size so that the script
can be checked on a CPU: ``python bench/bench_gpu.py --device cpu --tiny --cpu-threads 1``.

Run on a GPU: ``python bench/bench_gpu.py`` (``--budget 540`` seconds by default).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_scale import train_dog_tree
from bench.bench_sparse import (
    DogData,
    dog_spec,
    eval_grad_seconds,
    even_rows,
    exact_vs_sparse,
    flat_spec,
    load_dog_features,
    objective,
    scaling,
    shared_data_dir,
    throughput,
)
from hgplvm import HGPLVM

#: Sizes of each section: (GPU run, --tiny CPU check).
SIZES = {
    "ratio": ({"tree": 8000, "exact": 4000}, {"tree": 500, "exact": 300}),
    "dtype": ({"tree": 45000, "exact": 8000}, {"tree": 600, "exact": 300}),
    "exact": ({"sizes": [1000, 2000, 4000, 8000, 16000], "train_max": 8000, "iters": 30},
              {"sizes": [200, 400], "train_max": 200, "iters": 3}),
    "scaling": ({"sparse": [1000, 4000, 16000, 64000], "exact": [1000, 2000, 4000, 8000], "steps": 5},
                {"sparse": [300, 600], "exact": [200], "steps": 2}),
    "throughput": ({"sparse": [1000, 8000, 45000], "exact": [1000, 4000, 8000], "steps": 5},
                   {"sparse": [300], "exact": [200], "steps": 1}),
    "scale": ({"frames": 45000, "iters": 100}, {"frames": 800, "iters": 3}),
}


def _time_pair(data: DogData, N: int, spec_fn, device: torch.device, dtype: torch.dtype, reps: int = 3) -> tuple[float, float]:
    rows = even_rows(data.Y.shape[0], N)
    m = HGPLVM(spec_fn(), data.Y[rows], device=device, dtype=dtype)
    return eval_grad_seconds(m, reps=reps), objective(m)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--tiny", action="store_true", help="tiny sizes, to check the script on a CPU")
    ap.add_argument("--budget", type=float, default=540.0, help="seconds; later sections are skipped after it")
    ap.add_argument("--sections", default="ratio,dtype,exact,scaling,throughput,scale")
    ap.add_argument("--M", type=int, default=100)
    ap.add_argument("--data", default="auto", choices=("auto", "mann", "gaits"))
    ap.add_argument("--cpu-threads", type=int, default=os.cpu_count() or 1,
                    help="torch threads for the CPU side (default: all cores; 1 on a shared machine)")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    start = time.perf_counter()
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA device here; to check the script on a CPU: "
                         "python bench/bench_gpu.py --device cpu --tiny --cpu-threads 1")
    pick = 1 if args.tiny else 0
    cpu_threads = args.cpu_threads
    torch.set_num_threads(cpu_threads)
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({platform.processor() or platform.machine()})"
    print(f"card: {card}; torch {torch.__version__}; CUDA {torch.version.cuda}; {cpu_threads} CPU threads")
    source = args.data
    if source == "auto":
        source = "mann" if (shared_data_dir() / "mann-dog" / "train").is_dir() else "gaits"
    data = load_dog_features(source, gait_clips=6 if args.tiny else 24, gait_seconds=10.0)
    total, D = data.Y.shape
    print(f"data: {data.description}")

    def fit(sizes: list[int]) -> list[int]:
        """Sizes that the data can give (gaits give fewer frames than MANN)."""
        return sorted({min(n, total) for n in sizes})

    def log(s: str) -> None:
        print(s, flush=True)

    for section in (s.strip() for s in args.sections.split(",") if s.strip()):
        spent = time.perf_counter() - start
        if spent > args.budget:
            log(f"[{section}] skipped: {spent:.0f} s of the {args.budget:.0f} s budget spent")
            continue
        size = {k: (fit(v) if isinstance(v, list) else v) for k, v in SIZES[section][pick].items()}
        for k in ("tree", "exact", "frames"):
            if isinstance(size.get(k), int):
                size[k] = min(size[k], total)
        t = time.perf_counter()
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        if section == "ratio":
            log(f"[ratio] objective + gradient, CPU ({cpu_threads} threads) vs {dev}, float64")
            cases = (("sparse dog tree", size["tree"], lambda: dog_spec(data.part_columns, 3, args.M)),
                     ("exact one node", size["exact"], lambda: flat_spec(D, 3)))
            for name, N, fn in cases:
                t_cpu, f_cpu = _time_pair(data, N, fn, torch.device("cpu"), torch.float64)
                t_dev, f_dev = _time_pair(data, N, fn, dev, torch.float64)
                log(f"  {name:<16} N = {N:>6}: CPU {t_cpu:.4f} s, {dev} {t_dev:.4f} s, CPU/device {t_cpu / t_dev:.1f}x; "
                    f"objective relative difference {abs(f_cpu - f_dev) / abs(f_cpu):.1e}")
        elif section == "dtype":
            log(f"[dtype] float32 vs float64 on {dev}")
            cases = (("sparse dog tree", size["tree"], lambda: dog_spec(data.part_columns, 3, args.M)),
                     ("exact one node", size["exact"], lambda: flat_spec(D, 3)))
            for name, N, fn in cases:
                t64, f64 = _time_pair(data, N, fn, dev, torch.float64)
                t32, f32 = _time_pair(data, N, fn, dev, torch.float32)
                log(f"  {name:<16} N = {N:>6}: float64 {t64:.4f} s, float32 {t32:.4f} s, ratio {t64 / t32:.1f}x; "
                    f"objective relative difference {abs(f64 - f32) / abs(f64):.1e}")
        elif section == "exact":
            exact_vs_sparse(data, size["sizes"], M=args.M, iters=size["iters"], exact_train_max=size["train_max"],
                            exact_grad_max=10**9, device=dev, log=log)
        elif section == "scaling":
            scaling(data, size["sparse"], size["exact"], M=args.M, steps=size["steps"], device=dev, log=log)
        elif section == "throughput":
            throughput(data, size["sparse"], size["exact"], M=args.M, train_steps=size["steps"], device=dev, log=log)
        elif section == "scale":
            log(f"[scale] sparse dog tree on {size['frames']} frames, {size['iters']} L-BFGS steps, on {dev}")
            left = args.budget - (time.perf_counter() - start)
            train_dog_tree(data, size["frames"], M=args.M, iters=size["iters"], max_time=max(left - 60, 10),
                           report=25, device=dev, log=log)
        else:
            raise SystemExit(f"unknown section {section!r}")
        peak = f"; peak CUDA memory {torch.cuda.max_memory_allocated(dev) / 2**30:.2f} GiB" if dev.type == "cuda" else ""
        log(f"  (section {section}: {time.perf_counter() - t:.0f} s{peak})")
    log(f"total {time.perf_counter() - start:.0f} s on {card}")


if __name__ == "__main__":
    main()
