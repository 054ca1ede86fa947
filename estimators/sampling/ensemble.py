"""The ensemble engine: emcee samplers of all frames in lockstep, the mode and Laplace start, the results.

:func:`run_ensemble` runs one :class:`emcee.EnsembleSampler` per frame, every log-probability request of
every frame gathered into one batched call (:class:`_Lockstep`); :func:`refine_and_laplace` finds the
mode (:func:`hgplvm.optim.batched_lbfgs` in whitened coordinates) and the Laplace covariance there;
:func:`run_sampler` does both and collects :class:`~estimators.sampling.PosteriorSamples`.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import threading
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import emcee
import numpy as np
import torch
from tqdm.auto import tqdm

from .options import SamplerOptions
from .posteriors import BatchedPosterior
from .results import PosteriorSamples

__all__ = ["run_ensemble", "run_sampler", "refine_and_laplace", "thinned", "hdf5_available", "check_run"]

_DT = torch.float64


class _LockedHDFBackend(emcee.backends.HDFBackend):
    """emcee's HDF5 backend with a process-wide lock around its writes (samplers run in threads)."""

    _lock = threading.Lock()

    def reset(self, nwalkers, ndim):  # type: ignore[override]
        with self._lock:
            return super().reset(nwalkers, ndim)

    def grow(self, ngrow, blobs):  # type: ignore[override]
        with self._lock:
            return super().grow(ngrow, blobs)

    def save_step(self, state, accepted):  # type: ignore[override]
        with self._lock:
            return super().save_step(state, accepted)


def hdf5_available() -> None:
    if importlib.util.find_spec("h5py") is None:
        raise ImportError("the HDF5 backend needs h5py: install the 'sampling' extra, "
                          "pip install 'hgplvm[sampling]' (or pip install h5py)")


class _Lockstep:
    """Gathers the log-probability requests of the samplers of ``T`` frames and evaluates them together.

    Each frame's sampler runs in its own thread; a request waits until every frame still running has
    submitted one, then all are evaluated in one batched call. Frames that finish leave the batch, so
    samplers may make different numbers of calls (any emcee move).
    """

    def __init__(self, posterior: BatchedPosterior, T: int) -> None:
        self.post, self.T = posterior, T
        self.cv = threading.Condition()
        self.pending: dict[int, np.ndarray] = {}
        self.results: dict[int, np.ndarray] = {}
        self.active = T
        self.error: BaseException | None = None
        self.calls = 0

    def _evaluate(self) -> None:  # called with the lock held
        keys = sorted(self.pending)
        coords = [np.asarray(self.pending[k], dtype=np.float64) for k in keys]
        self.pending.clear()
        sizes = [c.shape[0] for c in coords]
        frames = np.repeat(np.asarray(keys, dtype=np.int64), sizes)
        try:
            lp = self.post.log_prob_numpy(np.concatenate(coords), frames)
        except BaseException as e:
            self.error = e
            self.cv.notify_all()
            raise
        for k, v in zip(keys, np.split(lp, np.cumsum(sizes)[:-1]), strict=True):
            self.results[k] = v
        self.calls += 1
        self.cv.notify_all()

    def _check(self) -> None:
        if self.error is not None:
            raise RuntimeError("another frame's log-probability evaluation failed") from self.error

    def function(self, t: int):
        def log_prob(coords: np.ndarray) -> np.ndarray:
            with self.cv:
                self._check()
                self.pending[t] = coords
                if len(self.pending) == self.active:
                    self._evaluate()
                while t not in self.results:
                    self._check()
                    self.cv.wait()
                return self.results.pop(t)

        return log_prob

    def finish(self, error: BaseException | None = None) -> None:
        with self.cv:
            self.active -= 1
            if error is not None and self.error is None:
                self.error = error
                self.cv.notify_all()
            elif self.pending and len(self.pending) == self.active and self.error is None:
                self._evaluate()


def _check_walkers(W: int, n: int) -> None:
    if W < 2 * n:
        raise ValueError(f"emcee's ensemble moves need at least 2 x {n} = {2 * n} walkers for {n} parameters, "
                         f"got {W}")
    if W % 2:
        raise ValueError(f"use an even number of walkers, got {W}")


def _samplers(posterior: BatchedPosterior, p0: np.ndarray, lock: _Lockstep | None, seed: int, moves: Any,
              backend: str | os.PathLike[str] | None) -> list[emcee.EnsembleSampler]:
    """One seeded sampler per frame, its log probability through ``lock`` (None: one frame, called directly)."""
    T, W, n = p0.shape
    backends: list[Any] = [None] * T
    if backend is not None:
        hdf5_available()
        backends = [_LockedHDFBackend(str(backend), name=f"frame_{t}") for t in range(T)]
    seeds = np.random.SeedSequence(seed).generate_state(T)

    def direct(c: np.ndarray) -> np.ndarray:
        return posterior.log_prob_numpy(c, np.zeros(c.shape[0], dtype=np.int64))

    samplers = []
    for t in range(T):
        fn = direct if lock is None else lock.function(t)
        s = emcee.EnsembleSampler(W, n, fn, vectorize=True, moves=moves, backend=backends[t])
        s.random_state = np.random.RandomState(int(seeds[t])).get_state()
        samplers.append(s)
    return samplers


def _run_threads(work: Any, lock: _Lockstep, T: int) -> None:
    """``work(t)`` for every frame in its own thread; the first error (of the lockstep or a frame) is raised."""
    errors: list[BaseException | None] = [None] * T

    def thread(t: int) -> None:
        err = None
        try:
            work(t)
        except BaseException as e:  # noqa: BLE001 - re-raised below
            err = errors[t] = e
        lock.finish(err)

    threads = [threading.Thread(target=thread, args=(t,), daemon=True, name=f"emcee-frame-{t}") for t in range(T)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if lock.error is not None:
        raise lock.error
    for e in errors:
        if e is not None:
            raise e


def run_ensemble(posterior: BatchedPosterior, p0: np.ndarray, steps: int, *, thin_by: int = 1, seed: int = 0,
                 moves: Any = None, backend: str | os.PathLike[str] | None = None,
                 progress: bool = False) -> list[emcee.EnsembleSampler]:
    """Run one emcee sampler per frame of ``posterior`` from walkers ``p0`` (T, W, n), in lockstep.

    Every log-probability call of every sampler is batched into one evaluation of
    ``posterior.log_prob_numpy`` (see :class:`_Lockstep`; one frame needs no thread). ``backend``: an
    HDF5 file (groups ``frame_<t>``) written while running. Returns the samplers (``steps`` stored states
    each, every ``thin_by``-th move). Seeded: one random stream per frame from ``seed``.
    """
    T, W, n = p0.shape
    _check_walkers(W, n)
    lock = None if T == 1 else _Lockstep(posterior, T)
    samplers = _samplers(posterior, p0, lock, seed, moves, backend)
    bar = tqdm(total=steps * thin_by, desc="emcee", disable=not progress, leave=False)

    def work(t: int) -> None:
        for _ in samplers[t].sample(p0[t], iterations=steps, thin_by=thin_by, store=True):
            if t == 0:
                bar.update(thin_by)

    try:
        if lock is None:
            work(0)
        else:
            _run_threads(work, lock, T)
    finally:
        bar.close()
    return samplers


def _hessian(fun, x: torch.Tensor, h: float = 1e-4) -> torch.Tensor:
    """``(T, n, n)`` Hessians of the independent rows of ``fun`` at ``x`` (T, n): central differences of
    the autograd gradient (2 n batched gradient evaluations), symmetrised."""
    T, n = x.shape

    def grad(xv: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            xv = xv.detach().requires_grad_(True)
            (g,) = torch.autograd.grad(fun(xv).sum(), xv)
        return g

    H = torch.zeros(T, n, n, dtype=_DT)
    for i in range(n):
        e = torch.zeros(n, dtype=_DT)
        e[i] = h
        H[:, :, i] = (grad(x + e) - grad(x - e)) / (2 * h)
    return 0.5 * (H + H.transpose(-1, -2))


def _laplace_covariance(H: torch.Tensor, max_std: np.ndarray) -> np.ndarray:
    """``(T, n, n)`` covariance from Hessians of the negative log posterior: eigenvalues made positive
    (``|lambda|``, at least ``1 / max(max_std)^2``: a flat or concave direction gets a bounded width), then
    each marginal capped at ``max_std``."""
    Hn = H.detach().cpu().numpy()
    T, n, _ = Hn.shape
    floor = 1.0 / float(np.max(max_std)) ** 2
    cov = np.empty_like(Hn)
    for t in range(T):
        if np.isfinite(Hn[t]).all():
            w, V = np.linalg.eigh(Hn[t])
        else:
            w, V = np.ones(n), np.eye(n)
        w = np.maximum(np.abs(np.nan_to_num(w, nan=floor)), floor)
        C = (V / w) @ V.T
        sd = np.sqrt(np.clip(np.diag(C), 1e-300, None))
        scale = np.minimum(1.0, max_std / sd)
        cov[t] = C * scale[:, None] * scale[None, :]
    return cov


def refine_and_laplace(posterior: BatchedPosterior, x0: np.ndarray, iters: int, max_std: np.ndarray,
                        laplace: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Mode (T, n) and Laplace covariance (T, n, n) of the posterior, from ``x0``.

    The mode is found by :func:`hgplvm.optim.batched_lbfgs` in coordinates whitened by the Laplace
    covariance at ``x0`` (so that latents, radians and metres are on one footing); the covariance is the
    Laplace approximation at the mode.
    """
    from hgplvm.optim import batched_lbfgs

    T, n = x0.shape
    frames_all = torch.arange(T)

    def fun(x: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        return -posterior.log_prob(x, frames_all if rows is None else frames_all[rows])

    x = torch.as_tensor(x0, dtype=_DT)
    if iters > 0:
        L = torch.as_tensor(np.linalg.cholesky(_laplace_covariance(_hessian(fun, x), max_std)
                                               + 1e-15 * np.eye(n)), dtype=_DT)  # (T, n, n)

        def fun_u(u: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            return fun(x[rows] + (L[rows] @ u[..., None])[..., 0], rows)

        u, _, _ = batched_lbfgs(fun_u, torch.zeros(T, n, dtype=_DT), max_iter=iters, history=10, tol=1e-10)
        with torch.no_grad():
            x_new = x + (L @ u.detach()[..., None])[..., 0]
            f_new, f_old = fun(x_new), fun(x)
        x = torch.where((torch.isfinite(f_new) & (f_new <= f_old))[:, None], x_new, x)
    if not laplace:
        return x.numpy(), None
    return x.numpy(), _laplace_covariance(_hessian(fun, x), max_std)


def _initial_walkers(posterior: BatchedPosterior, mode: np.ndarray, cov: np.ndarray, walkers: int, scale: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Walkers ``(T, W, n)`` drawn from ``N(mode, scale^2 cov)``; a draw far below the mode's density (by
    more than ``max(25, 2 n)`` nats, where a Gaussian posterior has next to no mass) moves halfway to the
    mode until it is not (an ensemble cannot pull a stranded walker back)."""
    T, n = mode.shape
    p0 = np.empty((T, walkers, n))
    for t in range(T):
        L = np.linalg.cholesky(cov[t] + 1e-15 * np.eye(n))
        p0[t] = mode[t] + scale * rng.standard_normal((walkers, n)) @ L.T
    frames = np.repeat(np.arange(T), walkers)
    lp_mode = posterior.log_prob_numpy(mode, np.arange(T))
    gap = max(25.0, 2.0 * n)
    for _ in range(40):
        lp = posterior.log_prob_numpy(p0.reshape(-1, n), frames).reshape(T, walkers)
        bad = ~np.isfinite(lp) | (lp < lp_mode[:, None] - gap)
        if not bad.any():
            break
        p0[bad] = 0.5 * (p0[bad] + np.broadcast_to(mode[:, None], p0.shape)[bad])
    else:
        raise RuntimeError("could not place the walkers where the posterior is positive")
    return p0


def _autocorr(chain: np.ndarray) -> tuple[np.ndarray, bool]:
    """emcee's integrated autocorrelation time of a stored chain (S, W, n) and its reliability."""
    log = logging.getLogger("emcee.autocorr")
    level = log.level
    log.setLevel(logging.ERROR)  # quiet=True still logs "chain is shorter than 50 tau": we flag it instead
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tau = emcee.autocorr.integrated_time(chain, quiet=True)
    finally:
        log.setLevel(level)
    tau = np.where(np.isfinite(tau), tau, float(chain.shape[0]))
    return tau, bool(chain.shape[0] > 50 * np.max(tau))


def _collect(samplers: list[emcee.EnsembleSampler], burn: int, kind: str, names: Sequence[str],
             start: np.ndarray, info: dict[str, Any]) -> PosteriorSamples:
    chain = np.stack([s.get_chain() for s in samplers])  # (T, S, W, n)
    log_prob = np.stack([s.get_log_prob() for s in samplers])
    S = chain.shape[1]
    if not 0 <= burn < S:
        raise ValueError(f"burn must be in [0, {S}) stored steps, got {burn}")
    acc = np.stack([s.acceptance_fraction for s in samplers])
    taus, rel = zip(*(_autocorr(chain[t, burn:]) for t in range(chain.shape[0])), strict=True)
    return PosteriorSamples(kind, tuple(names), chain, log_prob, burn, start, acc, np.stack(taus),
                            np.array(rel), info=info)


def thinned(res: PosteriorSamples, max_samples: int, rng: np.random.Generator) -> np.ndarray:
    """``(T, M, n)`` post-burn samples thinned by half the median autocorrelation time, at most ``max_samples``."""
    T = res.num_frames
    out = []
    M = None
    for t in range(T):
        step = max(1, int(0.5 * np.median(res.autocorr_time[t])))
        s = res.chain[t, res.burn::step].reshape(-1, res.num_parameters)
        out.append(s)
        M = s.shape[0] if M is None else min(M, s.shape[0])
    M = min(int(M or 0), max_samples)
    return np.stack([s[np.sort(rng.choice(s.shape[0], size=M, replace=False))] for s in out])


def _default_burn(steps: int, burn: int | None) -> int:
    if burn is None:
        return steps // 4
    if not 0 <= burn < steps:
        raise ValueError(f"burn must be in [0, steps = {steps}), got {burn}")
    return int(burn)


def check_run(walkers: int, steps: int, thin_by: int) -> None:
    if steps < 2:
        raise ValueError(f"steps must be at least 2, got {steps}")
    if walkers < 2:
        raise ValueError(f"walkers must be at least 2, got {walkers}")
    if thin_by < 1:
        raise ValueError(f"thin_by must be >= 1, got {thin_by}")


def _partial_path(backend: Any) -> Path | None:
    if backend is None:
        return None
    p = Path(backend)
    return p.with_name(p.name + ".partial")


def run_sampler(post: BatchedPosterior, x0: np.ndarray, walkers: int, opts: SamplerOptions, kind: str,
                info: dict[str, Any], max_std: np.ndarray) -> PosteriorSamples:
    """Refine the mode from ``x0`` (T, n), start ``walkers`` walkers around it, run the ensemble and collect
    the chains (``kind`` and ``info`` go into the result; ``max_std`` (n,) caps the Laplace widths)."""
    check_run(walkers, opts.steps, opts.thin_by)
    b = _default_burn(opts.steps, opts.burn)
    if not opts.init_scale > 0:
        raise ValueError(f"init_scale must be positive, got {opts.init_scale}")
    t0 = time.perf_counter()
    mode, cov = refine_and_laplace(post, x0, opts.refine_iter, max_std)
    assert cov is not None
    rng = np.random.default_rng(opts.seed)
    p0 = _initial_walkers(post, mode, cov, walkers, opts.init_scale, rng)
    t1 = time.perf_counter()
    partial = _partial_path(opts.backend)
    if partial is not None:
        hdf5_available()
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.unlink(missing_ok=True)
    c1 = time.process_time()
    samplers = run_ensemble(post, p0, opts.steps, thin_by=opts.thin_by, seed=opts.seed, moves=opts.moves,
                            backend=partial, progress=opts.progress)
    t2 = time.perf_counter()
    c2 = time.process_time()
    moves_total = opts.steps * opts.thin_by
    info = {**info, "walkers": walkers, "steps": opts.steps, "thin_by": opts.thin_by, "burn": b,
            "refine_init_seconds": t1 - t0, "sampling_seconds": t2 - t1,
            "seconds_per_1000_steps": (t2 - t1) / moves_total * 1000.0,
            "sampling_cpu_seconds": c2 - c1, "cpu_seconds_per_1000_steps": (c2 - c1) / moves_total * 1000.0,
            "frames": post.num_frames, "torch_threads": torch.get_num_threads(),
            "backend": None if opts.backend is None else str(opts.backend)}
    res = _collect(samplers, b, kind, post.names, mode, info)
    if partial is not None:
        os.replace(partial, Path(opts.backend))  # type: ignore[arg-type]
    return res
