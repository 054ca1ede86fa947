"""Time reading every MANN dog BVH clip (../shared/data/mann-dog, train and test) with ``skeleton.read_bvh``.

Prints the clips, frames, seconds and frames per second of the full reader (hierarchy, MOTION parse,
validation, Euler -> rotation matrices, Motion construction), and, as a peer measured in the same run,
``numpy.loadtxt`` on the same MOTION rows (numbers only: no hierarchy, no checks, no rotations), with the
ratio. The best of ``--repeat`` runs is reported.

Run: ``python bench/bench_bvh_read.py`` (``--repeat 3`` by default; ``HGPLVM_SHARED_DATA`` overrides the
data location).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from skeleton import read_bvh

__all__ = ["main"]


def _data_dir() -> Path:
    env = os.environ.get("HGPLVM_SHARED_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return root / "mann-dog"


def _read_all(files: list[Path]) -> int:
    return sum(read_bvh(p, unit="cm").num_frames for p in files)


def _loadtxt_all(files: list[Path]) -> int:
    frames = 0
    for p in files:
        with open(p, "rb") as fh:
            lines = fh.read().split(b"\n")
        k = next(i for i, ln in enumerate(lines) if ln.startswith(b"Frame Time"))
        frames += np.loadtxt(lines[k + 1 :], ndmin=2).shape[0]
    return frames


def _best(fn, files: list[Path], repeat: int) -> tuple[int, float]:
    best = float("inf")
    frames = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        frames = fn(files)
        best = min(best, time.perf_counter() - t0)
    return frames, best


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per method; the best is reported")
    ap.add_argument("--no-peer", action="store_true", help="skip the numpy.loadtxt peer")
    args = ap.parse_args(argv)
    root = _data_dir()
    files = sorted(root.glob("train/*.bvh")) + sorted(root.glob("test/*.bvh"))
    if not files:
        raise SystemExit(f"no BVH files under {root}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}, "
          f"numpy {np.__version__}")
    frames, secs = _best(_read_all, files, args.repeat)
    print(f"read_bvh:      {len(files)} clips, {frames} frames, {secs:.2f} s, {frames / secs:,.0f} frames/s "
          f"(best of {args.repeat})")
    if not args.no_peer:
        pframes, psecs = _best(_loadtxt_all, files, args.repeat)
        assert pframes == frames, (pframes, frames)
        print(f"numpy.loadtxt: {len(files)} clips, {pframes} frames, {psecs:.2f} s, {pframes / psecs:,.0f} frames/s "
              f"(numbers only)")
        print(f"ratio loadtxt / read_bvh time: {psecs / secs:.2f}")


if __name__ == "__main__":
    main()
