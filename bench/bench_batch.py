"""Many clips: ``estimators.batch.fit_many`` serial against a Dask LocalCluster (clips/s, this machine), and
the bytes that cross the network per clip.

Inputs: simulated network output (docs/EVALUATION.md's default noise, seed = the clip's index) on every
``--every``-th frame of each test clip (default: the 8 MANN test clips, every 10th frame), one ``.npz`` per
clip in a scratch folder. The same inputs are fitted serially (this process) and on a LocalCluster of
``--workers`` processes (one thread, one torch thread each); the two runs' outputs are compared
(max abs difference of every array). Printed: wall seconds and clips/s of each run (the cluster's start
separately), the load average before and after, and the sizes of what travels: the worker plugin (the
model, once per worker), one task's arguments and one result per clip (Dask's own serialisation), and
the ``.npz`` written per clip (of the shortest and the longest clip, fitted once more for this).

Timings are wall clock on whatever else the machine runs: read them with the load average printed.

Run: ``python bench/bench_batch.py --model MODEL [--clips ../shared/data/mann-dog/test] [--every 10]
[--workers 2] [--scratch DIR] [--runs serial,local,address,bytes --address tcp://HOST:PORT]``
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimators.batch import _LOADED, _fit_task, fit_many, model_plugin, open_client  # noqa: E402
from estimators.dog import DogModel, read_motions  # noqa: E402
from estimators.simulate import point_parts, simulate_network  # noqa: E402


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def make_inputs(model: DogModel, clips_dir: str, every: int, out: Path) -> list[Path]:
    clips = read_motions(clips_dir)
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    paths = []
    for i, c in enumerate(clips):
        sim = simulate_network(c.subsample(every).positions(include_end_sites=True), pp, "default", seed=i)
        paths.append(out / f"{c.name}.npz")
        np.savez(paths[-1], joints=sim.joints, confidence=sim.confidence)
    return paths


def wire_bytes(obj: object) -> int:
    """Bytes of ``obj`` as Dask sends it (its serialisation families: numpy arrays out of band)."""
    from distributed.protocol import serialize_bytelist

    return sum(memoryview(b).nbytes for b in serialize_bytelist(obj))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--clips", default=str(ROOT.parent / "shared" / "data" / "mann-dog" / "test"))
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scratch", default=None, help="folder for inputs and outputs (default: a temporary one)")
    ap.add_argument("--runs", default="serial,local,bytes",
                    help="what to run: serial, local (a LocalCluster of --workers), address (--address), bytes")
    ap.add_argument("--address", default=None, help="a running Dask scheduler, for --runs address")
    args = ap.parse_args(argv)
    runs = [r.strip() for r in args.runs.split(",") if r.strip()]

    import torch

    torch.set_num_threads(1)
    scratch = Path(args.scratch or tempfile.mkdtemp(prefix="bench_batch-"))
    (scratch / "in").mkdir(parents=True, exist_ok=True)
    model = DogModel.load(args.model)
    inputs = make_inputs(model, args.clips, args.every, scratch / "in")
    frames = [int(np.load(p)["joints"].shape[0]) for p in inputs]
    print(f"{len(inputs)} clips, {sum(frames)} frames ({min(frames)}-{max(frames)} per clip), model "
          f"{Path(args.model).name} ({os.path.getsize(args.model)} bytes), 1 torch thread per process, "
          f"{os.cpu_count()} CPUs")

    done: dict[str, dict] = {}
    if "serial" in runs:
        print(f"serial: load before {_load()}")
        r = fit_many(args.model, inputs, scratch / "serial", scheduler="serial", resume=False, progress=False)
        print(f"serial: {r['wall_seconds']:.1f} s, {r['clips_per_second']:.3f} clips/s, "
              f"{sum(frames) / r['wall_seconds']:.1f} frames/s; load after {_load()}")
        done["serial"] = r
    for kind in ("local", "address"):
        if kind not in runs:
            continue
        print(f"{kind}: load before {_load()}")
        t0 = time.perf_counter()
        with open_client(args.address if kind == "address" else "local",
                         None if kind == "address" else args.workers) as (client, desc):
            start = time.perf_counter() - t0
            r = fit_many(args.model, inputs, scratch / kind, client=client, resume=False, progress=False)
        r["start"] = start
        print(f"{kind} ({desc}): client/cluster start {start:.1f} s; fit_many {r['wall_seconds']:.1f} s (the model "
              f"loaded in every worker included), {r['clips_per_second']:.3f} clips/s, "
              f"{sum(frames) / r['wall_seconds']:.1f} frames/s; with the start "
              f"{len(inputs) / (start + r['wall_seconds']):.3f} clips/s; "
              f"{len({x['worker'] for x in r['done']})} workers fitted clips; load after {_load()}")
        done[kind] = r
    for name, r in done.items():
        assert r["counts"]["done"] == len(inputs), (name, r["counts"])
        recs = sorted(r["done"], key=lambda x: x["input"])
        print(f"{name}: per clip fit wall s {[round(x['seconds'], 1) for x in recs]}, CPU s of the fitting thread "
              f"{[round(x['cpu_seconds'], 1) for x in recs]} (sum {sum(x['cpu_seconds'] for x in recs):.1f})")
        if name != "serial" and "serial" in done:
            diff = 0.0
            for p in inputs:
                with np.load(scratch / "serial" / f"{p.stem}.fit.npz") as a, \
                        np.load(scratch / name / f"{p.stem}.fit.npz") as b:
                    diff = max([diff] + [float(np.abs(a[k] - b[k]).max()) for k in a.files if a[k].dtype.kind == "f"])
            s = done["serial"]["wall_seconds"]
            print(f"serial vs {name}: max abs difference over every output array {diff:.3g}; speed-up "
                  f"{s / r['wall_seconds']:.2f} (fit_many), {s / (r['start'] + r['wall_seconds']):.2f} (with the start)")
    if "bytes" not in runs:
        print(f"scratch: {scratch}")
        return 0

    # what crosses the network
    blob = Path(args.model).read_bytes()
    import hashlib

    key = hashlib.sha256(blob).hexdigest()
    from distributed.protocol.pickle import dumps

    plugin = len(dumps(model_plugin(key, "model", blob)))
    from estimators.batch import read_joints_file

    _LOADED[key] = model
    sizes = []
    by_size = sorted(inputs, key=lambda p: os.path.getsize(p))
    for p in (by_size[0], by_size[-1]):  # the shortest and the longest clip (the result is fitted again)
        j, c = read_joints_file(p)
        res = _fit_task(key, j, c, {})
        res["result"].save_npz(scratch / "bytes.npz")
        sizes.append((wire_bytes((key, j, c, {})), wire_bytes(res), os.path.getsize(scratch / "bytes.npz"), j.shape[0]))
    a = np.array(sizes, dtype=np.float64)
    per_frame = a[:, :3] / a[:, 3:4]
    print(f"bytes: worker plugin (model) {plugin} once per worker; per clip: task arguments "
          f"{int(a[:, 0].min())}-{int(a[:, 0].max())} (mean {a[:, 0].mean():.0f}, {per_frame[:, 0].mean():.0f}/frame), "
          f"result {int(a[:, 1].min())}-{int(a[:, 1].max())} (mean {a[:, 1].mean():.0f}, {per_frame[:, 1].mean():.0f}/frame), "
          f"output .npz {a[:, 2].mean():.0f} mean ({per_frame[:, 2].mean():.0f}/frame)")
    print(f"scratch: {scratch}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
