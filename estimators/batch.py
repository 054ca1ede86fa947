"""Many clips at once: :func:`fit_many` fits a trained model to many joints files and :func:`evaluate_many`
runs the evaluation protocol one task per (clip, seed), on a Dask cluster (``dask.distributed``) or serially.

The only module of the project that imports dask (lazily: ``serial`` needs no dask; install the extra
``hgplvm[dask]`` for the others).

Schedulers
----------
``"serial"``
    In this process, one clip after another, without dask.
``"local"``
    A :class:`distributed.LocalCluster` made for the run: one worker process per core (or ``workers``),
    one thread per worker and ``threads`` torch threads (default 1) in each.
an address
    ``"tcp://HOST:8786"``: a running ``dask scheduler`` with its ``dask worker`` processes
    (``docs/batch.md``). Or pass a :class:`distributed.Client` as ``client``.

What travels
------------
The model travels once per worker: its file's bytes ride in a worker plugin (:func:`model_plugin`), which
the scheduler keeps and hands to workers that join or restart later; each worker process loads it once
and keeps it under its SHA-256. A task carries that key, one clip's joints and confidences and the fit
options; its result is the clip's :class:`estimators.fitting.FitResult`. The client reads the inputs and
writes the outputs, so workers need no shared file system.

Files of :func:`fit_many`
-------------------------
For an input ``walk.npz``: ``DIR/walk.fit.npz`` (the fit, written atomically by
:meth:`~estimators.fitting.FitResult.save_npz`), then ``DIR/walk.fit.done.json``, the done-marker (input
and model SHA-256, the options), written atomically after the fit. A rerun skips a clip whose marker
matches its input, model and options (resume) and refits the others. ``DIR/summary.json`` lists what was
done, what failed (with the error) and what was skipped.

Failures
--------
A clip whose input or fit raises ``ValueError`` (bad input: a corrupt file, wrong shapes, NaN) is
reported as failed with its error, is not retried, and the other clips carry on. Any other exception
raised inside a task is retried ``retries`` times by Dask. A worker that dies (killed, out of memory)
costs only the tasks it was running: the scheduler reruns them on other workers (up to
``distributed.scheduler.allowed-failures`` deaths per task, default 3; after that the clip fails with
``KilledWorker``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import pickle
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

__all__ = ["fit_many", "evaluate_many", "read_joints_file", "open_client", "model_plugin", "add_arguments",
           "fit_command", "SUMMARY", "WORKER_CONFIG"]

#: File name of the summary :func:`fit_many` writes into its output folder.
SUMMARY = "summary.json"
#: Dask settings of the workers of ``scheduler="local"`` (for ``dask worker`` elsewhere:
#: ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}

_INSTALL = 'pip install "hgplvm[dask]"'
# what each worker process has loaded: SHA-256 of the payload -> the model (fit) or the methods (evaluate)
_LOADED: dict[str, Any] = {}


# ---------------------------------------------------------------------------------------------- dask
def _distributed() -> Any:
    try:
        import distributed
    except ImportError as e:
        raise ImportError(f"the Dask schedulers need dask.distributed ({e}); install it with {_INSTALL}, or use "
                          "scheduler='serial'") from None
    return distributed


@contextlib.contextmanager
def open_client(scheduler: str = "local", workers: int | None = None, *, threads: int = 1
                ) -> Iterator[tuple[Any, str]]:
    """A Dask client for ``scheduler`` (see the module docstring), closed (with its cluster) on exit.

    Yields ``(client, description)``; ``client`` is None for ``"serial"``.
    """
    if scheduler == "serial":
        if workers not in (None, 1):
            raise ValueError(f"workers={workers} needs a Dask scheduler ('local' or an address), not 'serial'")
        yield None, "serial (this process)"
        return
    dd = _distributed()
    if scheduler == "local":
        n = int(workers) if workers is not None else (os.cpu_count() or 1)
        if n < 1:
            raise ValueError(f"workers must be >= 1, got {n}")
        import dask

        env = {k: str(threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
        # the worker's statistical profiler wakes every 10 ms for the GIL; on a busy machine that stalled
        # the fitting thread (bench/RESULTS.md, "many clips on Dask"); the nannies keep this setting
        with dask.config.set(WORKER_CONFIG):
            cluster = dd.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                      env=env)
        with cluster, dd.Client(cluster) as client:
            yield client, f"LocalCluster of {n} worker processes"
        return
    if workers is not None:
        raise ValueError(f"workers={workers} applies to scheduler='local'; a cluster at {scheduler} has the "
                         "workers started there (dask worker --nworkers ...)")
    if "://" not in scheduler and ":" not in scheduler:
        raise ValueError(f"scheduler must be 'serial', 'local' or a Dask scheduler address such as "
                         f"tcp://host:8786, got {scheduler!r}")
    with dd.Client(scheduler) as client:
        n = len(client.scheduler_info().get("workers", {}))
        yield client, f"{scheduler} ({n} workers at the start)"


@contextlib.contextmanager
def _session(client: Any, scheduler: str, workers: int | None, threads: int) -> Iterator[tuple[Any, str]]:
    if client is not None:
        n = len(client.scheduler_info().get("workers", {}))
        yield client, f"given client ({n} workers at the start)"
        return
    with open_client(scheduler, workers, threads=threads) as (c, desc):
        yield c, desc


def _plugin_class() -> type:
    """The :class:`distributed.WorkerPlugin` subclass, made on first use so that importing this module does
    not import dask; module ``__getattr__`` hands it to pickle as ``estimators.batch.ModelPlugin``."""
    global _PLUGIN_CLASS
    if _PLUGIN_CLASS is None:
        base = _distributed().WorkerPlugin

        class ModelPlugin(base):  # type: ignore[misc, valid-type]
            """Loads one payload (a model file's bytes, or pickled evaluation methods) into every worker
            process, once, under its SHA-256, and sets the worker's torch threads."""

            idempotent = True

            def __init__(self, key: str, kind: str, blob: bytes, threads: int = 1) -> None:
                self.key, self.kind, self.blob, self.threads = key, kind, blob, int(threads)
                self.name = f"hgplvm-{kind}-{key[:16]}"

            def setup(self, worker: Any) -> None:
                import torch

                torch.set_num_threads(self.threads)
                if self.key not in _LOADED:
                    _LOADED[self.key] = _load_payload(self.kind, self.blob)

            def teardown(self, worker: Any) -> None:
                _LOADED.pop(self.key, None)

        ModelPlugin.__module__, ModelPlugin.__qualname__ = __name__, "ModelPlugin"
        _PLUGIN_CLASS = ModelPlugin
    return _PLUGIN_CLASS


_PLUGIN_CLASS: type | None = None


def __getattr__(name: str) -> Any:
    if name == "ModelPlugin":
        return _plugin_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def model_plugin(key: str, kind: str, blob: bytes, threads: int = 1) -> Any:
    """A worker plugin that loads ``blob`` (``kind`` ``"model"``: a model file's bytes; ``"methods"``: pickled
    ``(methods, warm-up joints)``) once into every worker process under ``key``."""
    return _plugin_class()(key, kind, blob, threads)


def _load_payload(kind: str, blob: bytes) -> Any:
    if kind == "model":
        from .dog import DogModel

        with tempfile.TemporaryDirectory(prefix="hgplvm-model-") as d:
            p = Path(d) / "model.safetensors"
            p.write_bytes(blob)
            return DogModel.load(p)
    if kind == "methods":
        from .evaluate import warm_up

        methods, warm = pickle.loads(blob)  # noqa: S301 - the client's own methods, as Dask ships any task
        warm_up(methods, warm)
        return methods
    raise ValueError(f"unknown payload kind {kind!r}")


def _loaded(key: str) -> Any:
    try:
        return _LOADED[key]
    except KeyError:
        raise RuntimeError(f"payload {key[:16]} is not loaded in process {_worker_id()}: is the hgplvm worker "
                           "plugin registered?") from None


def _release(client: Any, key: str, kind: str) -> None:
    """Forget a payload after a run: in this process (serial) or on the workers (the plugin's teardown)."""
    if client is None:
        _LOADED.pop(key, None)
        return
    with contextlib.suppress(Exception):  # a cluster going down at the end of a run has nothing to forget
        client.unregister_worker_plugin(f"hgplvm-{kind}-{key[:16]}")


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------- tasks
def _fit_task(key: str, joints: np.ndarray, confidence: np.ndarray | None, options: Mapping[str, Any]
              ) -> dict[str, Any]:
    """One clip: the unit of work of :func:`fit_many`. A ``ValueError`` (bad input) is returned as the
    clip's error, not raised, so that Dask does not retry it; anything else raises (and is retried)."""
    from .fitting import fit_to_joints

    model = _loaded(key)
    cpu = time.thread_time()
    try:
        res = fit_to_joints(model, joints, confidence, **options)
    except ValueError as e:
        return {"error": f"{type(e).__name__}: {e}", "worker": _worker_id()}
    return {"result": res, "worker": _worker_id(), "cpu_seconds": time.thread_time() - cpu}


def _evaluate_task(key: str, frames: Any, clip: int, seed: int, noise: Any, parts: np.ndarray) -> dict[str, Any]:
    """One (clip, seed) unit of :func:`evaluate_many` (:func:`estimators.evaluate.evaluate_clip`)."""
    from .evaluate import evaluate_clip

    out = evaluate_clip(_loaded(key), frames, clip, seed, noise, parts)
    out["worker"] = _worker_id()
    return out


# ---------------------------------------------------------------------------------------------- inputs
def read_joints_file(path: str | os.PathLike[str], model: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Joints ``(T, P, 3)`` and confidences ``(T, P)`` (or None) from an ``.npz`` (``joints``[,
    ``confidence``]) or an ``.npy`` (joints) file; ``ValueError`` naming the file for anything unreadable.

    The file's first bytes are checked first (a corrupt file is named as such); the rest is
    :func:`estimators.joints_file.read_joints`, with the checks of ``hgplvm fit --joints``. With ``model`` (a
    dog model) a file that names its points (``joint_names``) is put in the model's point order, as one clip's
    ``hgplvm fit --joints`` does."""
    jf = _read_clip(path, model)
    return jf.joints, jf.confidence


def _read_clip(path: str | os.PathLike[str], model: Any) -> Any:
    """:func:`read_joints_file`'s :class:`~estimators.joints_file.JointsFile` (with the file's frame rate)."""
    from .joints_file import model_points, read_joints

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such joints file")
    if p.suffix not in (".npz", ".npy"):
        raise ValueError(f"{p}: joints must be an .npz (joints[, confidence]) or a .npy file")
    with open(p, "rb") as fh:
        head = fh.read(6)
    magic = {".npy": (b"\x93NUMPY",), ".npz": (b"PK\x03\x04", b"PK\x05\x06")}[p.suffix]
    if not head.startswith(magic):
        what = "a numpy .npy array" if p.suffix == ".npy" else "an .npz (zip) archive"
        raise ValueError(f"{p}: not {what} (the file starts with {head!r}); corrupt or of another format")
    return read_joints(p, *model_points(model)) if model is not None else read_joints(p)


def _expand_inputs(inputs: Sequence[str | os.PathLike[str]] | str | os.PathLike[str]) -> list[Path]:
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    out: list[Path] = []
    for x in inputs:
        p = Path(x)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix in (".npz", ".npy") and q.is_file())
            if not found:
                raise ValueError(f"{p}: folder without .npz/.npy joints files")
            out += found
        else:
            out.append(p)  # a missing or unreadable file fails as its own clip
    if not out:
        raise ValueError("no inputs")
    names: dict[str, Path] = {}
    for p in out:
        if p.stem in names:
            raise ValueError(f"two inputs would write the same output {p.stem}.fit.npz: {names[p.stem]} and {p}")
        names[p.stem] = p
    return out


@dataclass
class _Clip:
    path: Path
    out: Path
    marker: Path
    sha256: str | None


def _options_record(options: Mapping[str, Any]) -> dict[str, Any]:
    """The options as the done-marker stores them (JSON types: tuples become lists)."""
    from ._files import jsonable

    try:
        return json.loads(json.dumps(jsonable(dict(options))))
    except TypeError as e:
        raise ValueError(f"fit options must be JSON-able (numbers, strings, lists): {e}") from None


def _marker_matches(clip: _Clip, model_sha: str, options: Mapping[str, Any]) -> bool:
    if clip.sha256 is None or not (clip.marker.is_file() and clip.out.is_file()):
        return False
    try:
        m = json.loads(clip.marker.read_text())
    except (OSError, ValueError):
        return False
    return (m.get("input_sha256") == clip.sha256 and m.get("model_sha256") == model_sha
            and m.get("options") == options)


def _write_json(obj: Any, path: Path) -> None:
    from .evaluate import write_json

    write_json(obj, path)


# ---------------------------------------------------------------------------------------------- fit_many
def fit_many(
    model_path: str | os.PathLike[str],
    inputs: Sequence[str | os.PathLike[str]] | str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    client: Any = None,
    *,
    scheduler: str = "local",
    workers: int | None = None,
    options: Mapping[str, Any] | None = None,
    resume: bool = True,
    retries: int = 1,
    threads: int = 1,
    progress: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Fit the model in ``model_path`` to every joints file of ``inputs``, one task per clip.

    Parameters
    ----------
    model_path
        A model file written by :meth:`estimators.dog.DogModel.save` (``hgplvm train``).
    inputs
        Joints files (``.npz`` with ``joints`` (T, P, 3) metres and optional ``confidence`` (T, P), or
        ``.npy``) or folders of them; one output per file, named by its stem.
    out_dir
        Output folder: ``STEM.fit.npz``, ``STEM.fit.done.json`` per clip and ``summary.json``.
    client
        A :class:`distributed.Client` to use (left open); None: make one for ``scheduler``.
    scheduler, workers
        ``"serial"``, ``"local"`` (with ``workers`` processes, default one per core) or a scheduler address.
    options
        Keyword options of :func:`estimators.fitting.fit_to_joints` (JSON-able), the same for every clip:
        :class:`~estimators.fitting.FitOptions` fields and ``init`` (a name: ``"encoder"``, ...), ``refine``
        (``hgplvm fit INPUT... --out-dir`` passes the start that it gives one clip: the dog encoder when the
        file has one).
    resume
        Skip clips whose done-marker matches their input, the model and ``options``.
    retries
        Dask retries of a task that raised something other than ``ValueError``.
    threads
        Torch threads per worker process.
    callback
        Called on the client with each clip's record (done or failed) as it arrives; an exception from it
        stops the run (the summary is written first, marked ``interrupted``).

    Returns
    -------
    dict
        The summary also written to ``out_dir/summary.json``: ``done`` (input, output, frames, seconds,
        worker), ``failed`` (input, error), ``skipped`` (input, output), counts, wall seconds, clips/s.
    """
    from .fitting import FitOptions

    t0 = time.perf_counter()
    out = Path(out_dir)
    mp = Path(model_path)
    if not mp.is_file():
        raise FileNotFoundError(f"no model file at {mp}")
    blob = mp.read_bytes()
    model_sha = _sha256(blob)
    model = _load_payload("model", blob)  # a bad model file fails here, before any cluster starts
    opts = _options_record(options or {})
    unknown = set(opts) - set(FitOptions.__dataclass_fields__) - {"init", "refine"}
    if unknown:
        raise ValueError(f"unknown fit options {sorted(unknown)}; see estimators.fitting.FitOptions")
    if not isinstance(opts.get("init", "starts"), str):
        raise ValueError(f"options' init must be 'encoder', 'window_encoder' or 'starts' (a name), got {opts['init']!r}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    paths = _expand_inputs(inputs)
    out.mkdir(parents=True, exist_ok=True)
    clips = [_Clip(p, out / f"{p.stem}.fit.npz", out / f"{p.stem}.fit.done.json",
                   _file_sha256(p) if p.is_file() else None) for p in paths]
    summary: dict[str, Any] = {
        "model": {"path": str(mp), "sha256": model_sha, "bytes": len(blob)}, "options": opts,
        "inputs": len(clips), "done": [], "failed": [], "skipped": [], "interrupted": None,
    }
    todo: list[_Clip] = []
    for c in clips:
        if resume and _marker_matches(c, model_sha, opts):
            summary["skipped"].append({"input": str(c.path), "output": str(c.out)})
        else:
            c.marker.unlink(missing_ok=True)  # an output without its marker is not done
            todo.append(c)
    # the largest inputs (the longest clips) first: less time with workers idle at the end
    todo.sort(key=lambda c: -(c.path.stat().st_size if c.path.is_file() else 0))
    with _session(client, scheduler, workers, threads) as (cl, desc):
        summary["scheduler"] = desc
        rec = _FitRecorder(summary, model_sha, opts, tqdm(total=len(todo), desc="fit", unit="clip",
                                                          disable=not progress), callback, model)
        pending: dict[Any, _Clip] = {}
        try:
            if cl is None:
                _LOADED[model_sha] = model
                for c in todo:
                    data = rec.read(c)
                    if data is not None:
                        rec.record(c, _fit_task(model_sha, *data))
            else:
                cl.register_plugin(model_plugin(model_sha, "model", blob, threads))
                _fit_on_cluster(cl, todo, rec, pending, retries)
        except BaseException as e:
            for fut in pending:
                fut.cancel()
            summary["interrupted"] = f"{type(e).__name__}: {e}"
            raise
        finally:
            rec.bar.close()
            _release(cl, model_sha, "model")
            wall = time.perf_counter() - t0
            summary["counts"] = {k: len(summary[k]) for k in ("done", "failed", "skipped")}
            summary["wall_seconds"] = wall
            summary["clips_per_second"] = len(summary["done"]) / wall if wall > 0 else None
            summary["load_average"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
            _write_json(summary, out / SUMMARY)
    return summary


class _FitRecorder:
    """Writes each clip's result as it arrives: its ``.fit.npz`` and done-marker, its record in the
    summary, the progress bar, the caller's callback."""

    def __init__(self, summary: dict[str, Any], model_sha: str, opts: Mapping[str, Any], bar: Any,
                 callback: Callable[[dict[str, Any]], None] | None, model: Any = None) -> None:
        self.summary, self.model_sha, self.opts, self.bar, self.callback = summary, model_sha, opts, bar, callback
        self.model = model

    def record(self, clip: _Clip, res: Mapping[str, Any]) -> None:
        summary = self.summary
        if "error" in res:
            rec = {"input": str(clip.path), "error": f"{clip.path}: {res['error']}", "worker": res.get("worker")}
            summary["failed"].append(rec)
        else:
            fit = res["result"]
            fit.save_npz(clip.out)
            rec = {"input": str(clip.path), "output": str(clip.out), "frames": fit.num_frames,
                   "flagged": int(fit.flagged.sum()), "seconds": float(fit.seconds),
                   "cpu_seconds": float(res["cpu_seconds"]), "worker": res["worker"]}
            _write_json({**rec, "input_sha256": clip.sha256, "model_sha256": self.model_sha, "options": self.opts,
                         "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}, clip.marker)
            summary["done"].append(rec)
        self.bar.update(1)
        self.bar.set_postfix(failed=len(summary["failed"]), skipped=len(summary["skipped"]))
        if self.callback is not None:
            self.callback(rec)

    def read(self, clip: _Clip) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]] | None:
        """The clip's joints (in the model's point order where the file names its points), confidences and fit
        options (a whole-clip fit at the file's frame rate unless the options give one, as one clip's
        ``hgplvm fit --joints``), or None (recorded as failed) for an unreadable file."""
        try:
            jf = _read_clip(clip.path, self.model)
        except ValueError as e:
            self.record(clip, {"error": str(e).removeprefix(f"{clip.path}: ")})
            return None
        opts = dict(self.opts)
        if jf.fps and self.model is not None and float(opts.get("completion", 0) or 0) > 0 and not opts.get("sequence"):
            from .completion import rate_mismatch

            mismatch = rate_mismatch(self.model, jf.fps)  # as one clip's --footage
            if mismatch:
                self.record(clip, {"error": mismatch})
                return None
        so = opts.get("sequence_options")
        if opts.get("sequence") and isinstance(so, dict) and jf.fps and "fps" not in so:
            opts["sequence_options"] = {**so, "fps": float(jf.fps)}
        return jf.joints, jf.confidence, opts


def _fit_on_cluster(cl: Any, todo: list[_Clip], rec: _FitRecorder, pending: dict[Any, _Clip], retries: int) -> None:
    """One task per clip on the cluster; inputs are read as the run goes, a few tasks ahead of the workers
    (``pending``: the futures not yet recorded, for the caller to cancel on an interruption)."""
    dd = _distributed()
    n_workers = max(1, len(cl.scheduler_info().get("workers", {})))
    window = 2 * n_workers + 2
    queue = iter(todo)
    ac = dd.as_completed()

    def feed() -> None:
        while len(pending) < window:
            c = next(queue, None)
            if c is None:
                return
            data = rec.read(c)
            if data is None:
                continue
            fut = cl.submit(_fit_task, rec.model_sha, *data, pure=False, retries=retries,
                            key=f"hgplvm-fit-{c.path.stem}-{uuid.uuid4().hex[:8]}")
            pending[fut] = c
            ac.add(fut)

    feed()
    for fut in ac:
        c = pending.pop(fut)
        try:
            res = fut.result()
        except Exception as e:  # noqa: BLE001 - retries spent or workers lost: this clip fails
            res = {"error": f"{type(e).__name__}: {e}"}
        rec.record(c, res)
        feed()


# ---------------------------------------------------------------------------------------------- evaluate_many
def evaluate_many(
    methods: Sequence[Any],
    clips: Sequence[Any] | str | os.PathLike[str],
    client: Any = None,
    *,
    scheduler: str = "local",
    workers: int | None = None,
    every: int = 20,
    seeds: Sequence[int] = (0, 1, 2),
    noise: Any = "default",
    retries: int = 1,
    threads: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """The evaluation protocol of :func:`estimators.evaluate.evaluate`, one task per (clip, seed).

    Each task is :func:`estimators.evaluate.evaluate_clip` (every method fits that clip's frames alone);
    the methods travel once per worker (a worker plugin) and are warmed up there as in ``evaluate``. Every
    scheduler gives the same results but for the timings (``fps``, ``machine``); a failed unit raises
    ``RuntimeError`` naming its clip and seed. The results carry ``batch``: scheduler, units, wall seconds.
    """
    from .evaluate import assemble, prepare

    t0 = time.perf_counter()
    clips, noise_name, noise_m, frames, pp = prepare(methods, clips, every, noise, progress=progress)
    warm = np.concatenate([f.positions(include_end_sites=True) for f in frames[:2]])[:2]
    blob = pickle.dumps((list(methods), warm))
    key = _sha256(blob)
    units = [(int(s), i) for s in seeds for i in range(len(frames))]
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(units), desc="evaluate", unit="clip-seed", disable=not progress)
    with _session(client, scheduler, workers, threads) as (cl, desc):
        try:
            if cl is None:
                _LOADED[key] = _load_payload("methods", blob)
                for s, i in units:
                    results.append(_evaluate_task(key, frames[i], i, s, noise_m, pp))
                    bar.update(1)
            else:
                dd = _distributed()
                cl.register_plugin(model_plugin(key, "methods", blob, threads))
                futs = {cl.submit(_evaluate_task, key, frames[i], i, s, noise_m, pp, pure=False, retries=retries,
                                  key=f"hgplvm-evaluate-{i}-{s}-{uuid.uuid4().hex[:8]}"): (s, i) for s, i in units}
                try:
                    for fut in dd.as_completed(futs):
                        s, i = futs[fut]
                        try:
                            results.append(fut.result())
                        except Exception as e:
                            raise RuntimeError(f"evaluate: clip {clips[i].name!r} seed {s} failed: "
                                               f"{type(e).__name__}: {e}") from e
                        bar.update(1)
                finally:
                    for fut in futs:
                        fut.cancel()
        finally:
            bar.close()
            _release(cl, key, "methods")
    res = assemble(methods, clips, results, every=every, seeds=seeds, noise_name=noise_name, noise=noise_m)
    res["batch"] = {"scheduler": desc, "units": len(units), "wall_seconds": time.perf_counter() - t0,
                    "workers": sorted({r["worker"] for r in results})}
    return res


# ---------------------------------------------------------------------------------------------- command line
def add_arguments(fit: argparse.ArgumentParser, evaluate: argparse.ArgumentParser) -> None:
    """Add the many-clip options to the ``hgplvm fit`` and ``hgplvm evaluate`` parsers."""
    fit.add_argument("inputs", nargs="*", metavar="INPUT",
                     help="many joints files (.npz/.npy) or folders of them, one fit per clip into --out-dir "
                     "(instead of --joints/--out)")
    fit.add_argument("--out-dir", default=None, help="folder of the fits of INPUT...: STEM.fit.npz, its "
                     "done-marker STEM.fit.done.json, and summary.json; a rerun skips clips already done")
    fit.add_argument("--no-resume", dest="resume", action="store_false",
                     help="refit clips already done in --out-dir")
    for p in (fit, evaluate):
        p.add_argument("--scheduler", default=None,
                       help="where clips run: 'serial' (this process), 'local' (a Dask LocalCluster, one worker "
                       "process per core; the default for fit INPUT...) or a Dask scheduler address "
                       "tcp://HOST:8786 (evaluate: one task per clip and seed)")
        p.add_argument("--workers", type=int, default=None,
                       help="worker processes of --scheduler local (default: one per core)")
        p.add_argument("--retries", type=int, default=1,
                       help="Dask retries of a task that raised an unexpected error (bad input is not retried)")


def fit_command(args: argparse.Namespace, options: Mapping[str, Any]) -> int:
    """``hgplvm fit INPUT... --out-dir DIR [--scheduler ...]``; exit status 1 when a clip failed."""
    if args.joints or args.out or args.bvh:
        raise ValueError("give either --joints FILE --out FIT.npz (one clip) or INPUT... --out-dir DIR (many), "
                         "not both (--bvh is for one clip)")
    if not args.inputs:
        raise ValueError("--out-dir/--scheduler need INPUT joints files or folders")
    if not args.out_dir:
        raise ValueError("INPUT... needs --out-dir DIR")
    s = fit_many(args.model, args.inputs, args.out_dir, scheduler=args.scheduler or "local", workers=args.workers,
                 options=options, resume=args.resume, retries=args.retries, threads=args.threads or 1,
                 progress=args.progress)
    c = s["counts"]
    print(f"{c['done']} fitted, {c['skipped']} skipped (done before), {c['failed']} failed in "
          f"{s['wall_seconds']:.1f} s ({s['clips_per_second'] or 0:.2f} clips/s) on {s['scheduler']}; "
          f"summary {Path(args.out_dir) / SUMMARY}")
    for f in s["failed"]:
        print(f"failed: {f['error']}", file=sys.stderr)
    return 1 if s["failed"] else 0
