"""Sparse vs exact H-GPLVM nodes on MANN dog features: time, objective, scaling, throughput, and GPy.

Data: the 34 *training* clips of ``../shared/data/mann-dog/train`` (60 fps, 72,360 frames), features of
:class:`skeleton.features.FeatureLayout` (6-D rotations, heading removed; 127 columns in the seven dog
parts), ``N`` frames spread evenly over the concatenated clips. The test clips are never read.

Sections (``--sections``, comma separated; all by default):

``exact``      one-node GPLVM (q = 3, all 127 columns) exact vs sparse (VFE, M inducing, k-means) for each N:
               time of one objective + gradient evaluation, objective per frame at the shared PCA start,
               training ``--iters`` L-BFGS steps of the sparse model, and the *exact* objective at the
               sparse-trained parameters (how good the sparse solution is by the exact criterion); for
               N <= ``--exact-train-max`` the exact model is trained as well and compared.
``scaling``    the 9-node dog tree (RGBD-Dog Fig. 14), all nodes sparse: seconds per evaluation and per
               L-BFGS step vs N, and the exact tree at small N; log-log slopes.
``throughput`` fitting new frames: ``model.project`` of held-out frames (frames between the training
               frames, not the test clips) and ``model.decode`` of root latents, frames/s vs N, exact vs
               sparse tree. Models are trained ``--throughput-steps`` steps only (a speed measurement).
``gpy``        this library's sparse GPLVM vs GPy's ``SparseGPLVM`` (the same VFE objective: checked equal at
               the start) and ``BayesianGPLVM`` (a different, variational objective) on the same data and
               start: time per evaluation, ``--iters`` iterations, final objective, training reconstruction RMSE.

Run: ``python bench/bench_sparse.py [--sections exact,scaling,throughput,gpy] [--threads 1]``; see
``--help`` for sizes. Every figure in ``bench/RESULTS.md`` ("hgplvm: sparse nodes and scale") comes from it.
:mod:`bench.bench_gpu` runs the same functions on a CUDA device.
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.cmu import shared_data_dir
from hgplvm import HGPLVM, TreeSpec
from skeleton import dogs

__all__ = [
    "DogData",
    "load_dog_features",
    "dog_spec",
    "flat_spec",
    "even_rows",
    "held_out_rows",
    "eval_grad_seconds",
    "exact_vs_sparse",
    "scaling",
    "throughput",
    "gpy_comparison",
    "peak_rss_gib",
]

LEAVES = dogs.LEAF_NAMES
INTERNAL = {"legs": dogs.LEGS, "root": ("tail", "legs", "spine", "head")}


# ---------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class DogData:
    """Feature rows ``Y`` (T, D) of all frames, ``sequences`` (T,) clip ids, part column ranges."""

    Y: np.ndarray
    sequences: np.ndarray
    part_columns: dict[str, tuple[int, int]]
    description: str


def load_dog_features(source: str = "mann", *, gait_clips: int = 12, gait_seconds: float = 10.0) -> DogData:
    """Dog features: ``"mann"`` (the 34 MANN training clips, 60 fps) or ``"gaits"`` (``gait_clips`` procedural
    walks, trots and canters of ``gait_seconds`` each at 60 fps, :mod:`skeleton.gaits` on the MANN skeleton,
    for machines without the shared data; about 1 s of CPU per 100 frames to generate)."""
    from skeleton import dogs, read_bvh
    from skeleton.features import FeatureLayout

    if source == "mann":
        folder = shared_data_dir() / "mann-dog" / "train"
        files = sorted(folder.glob("*.bvh"))
        if not files:
            raise FileNotFoundError(f"no MANN training clips in {folder} (set HGPLVM_SHARED_DATA or use gaits)")
        motions = [read_bvh(f) for f in files]
        desc = f"MANN dog, {len(files)} training clips of {folder}"
    elif source == "gaits":
        from skeleton import gaits

        sk = dogs.mann_skeleton()
        kinds = ("walk", "trot", "canter")
        motions = [gaits.generate(sk, kinds[i % 3], duration=gait_seconds, seed=i) for i in range(gait_clips)]
        desc = f"procedural gaits (skeleton.gaits, MANN skeleton), {gait_clips} clips of {gait_seconds:g} s at 60 fps"
    else:
        raise ValueError(f"source must be 'mann' or 'gaits', got {source!r}")
    layout = FeatureLayout.for_skeleton(motions[0].skeleton, dogs.MANN_PARTS, representation="sixd",
                                        ignore_joint_translations=True)
    Ys, seqs = [], []
    for i, m in enumerate(motions):
        Y, _ = layout.to_features(m)
        Ys.append(Y)
        seqs.append(np.full(Y.shape[0], i))
    Y = np.concatenate(Ys)
    return DogData(Y, np.concatenate(seqs), dict(layout.part_columns), f"{desc}: {Y.shape[0]} frames x {Y.shape[1]} columns")


def even_rows(total: int, n: int, offset: float = 0.0) -> np.ndarray:
    """``n`` row indices spread evenly over ``total`` rows (``offset`` in units of the spacing)."""
    if n > total:
        raise ValueError(f"asked for {n} rows of {total}")
    step = total / n
    return np.minimum(np.floor((np.arange(n) + offset) * step).astype(np.int64), total - 1)


def held_out_rows(total: int, rows: np.ndarray, k: int) -> np.ndarray:
    """``k`` rows spread evenly over the rows *not* in ``rows`` (frames between training frames)."""
    rest = np.setdiff1d(np.arange(total), rows)
    return rest[even_rows(rest.size, min(k, rest.size))]


def dog_spec(part_columns: dict[str, tuple[int, int]], q: int = 3, inducing: int | None = None,
             root_prior: str = "normal") -> TreeSpec:
    """The 9-node dog tree (leaves = the seven parts, ``legs`` over the four legs, ``root``)."""
    nodes: list[dict[str, Any]] = [{"name": p, "latent_dim": q, "columns": [list(part_columns[p])]} for p in LEAVES]
    nodes += [{"name": k, "latent_dim": q, "children": list(v)} for k, v in INTERNAL.items()]
    if inducing is not None:
        for nd in nodes:
            nd["inducing"] = inducing
    return TreeSpec.from_dict({"nodes": nodes, "root_prior": root_prior})


def flat_spec(D: int, q: int = 3, inducing: int | None = None, root_prior: str = "normal") -> TreeSpec:
    node: dict[str, Any] = {"name": "root", "latent_dim": q, "columns": [[0, D]]}
    if inducing is not None:
        node["inducing"] = inducing
    return TreeSpec.from_dict({"nodes": [node], "root_prior": root_prior})


# ---------------------------------------------------------------------------------------------- timing
def sync(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def seconds(fn: Callable[[], Any], device: torch.device | str, reps: int = 3) -> float:
    """Median wall time of ``fn`` over ``reps`` runs after one warm-up (no warm-up when reps == 1)."""
    if reps > 1:
        fn()
    ts = []
    for _ in range(reps):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def eval_grad_seconds(model: HGPLVM, reps: int = 3) -> float:
    """Seconds of one ``log_joint()`` + backward."""

    def once() -> None:
        model.zero_grad(set_to_none=True)
        model.log_joint().backward()

    t = seconds(once, model.device, reps)
    model.zero_grad(set_to_none=True)
    return t


def train_seconds(model: HGPLVM, steps: int) -> tuple[float, Any]:
    """Train ``steps`` L-BFGS steps (no early stop); returns (seconds, last FitState)."""
    sync(model.device)
    t = time.perf_counter()
    states = model.fit(max_iter=steps, tol=0.0, gtol=0.0)
    sync(model.device)
    return time.perf_counter() - t, states[-1]


def objective(model: HGPLVM) -> float:
    with torch.no_grad():
        return float(model.log_joint())


def exact_twin(sparse: HGPLVM, spec: TreeSpec) -> HGPLVM:
    """An exact model with the latents and hyperparameters of ``sparse``."""
    m = HGPLVM(spec, sparse.Yn, init="none", dtype=sparse.dtype, device=sparse.device, sequences=sparse.sequences.cpu(),
               **sparse.options)
    state = {k: v for k, v in sparse.state_dict().items() if not k.endswith(".inducing")}
    m.load_state_dict(state)
    return m


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB; ``ru_maxrss`` is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _model(spec: TreeSpec, data: DogData, rows: np.ndarray, device: Any, dtype: torch.dtype, **options: Any) -> HGPLVM:
    return HGPLVM(spec, data.Y[rows], sequences=data.sequences[rows], device=device, dtype=dtype, **options)


def _slopes(ns: Sequence[int], ts: Sequence[float]) -> str:
    if len(ns) < 2:
        return "n/a"
    x, y = np.log(np.asarray(ns, float)), np.log(np.asarray(ts, float))
    fit = np.polyfit(x, y, 1)[0]
    pair = ", ".join(f"{a}->{b}: {math.log(tb / ta) / math.log(b / a):.2f}"
                     for a, b, ta, tb in zip(ns, ns[1:], ts, ts[1:], strict=False))
    return f"least-squares slope {fit:.2f} (pairwise {pair})"


# ---------------------------------------------------------------------------------------------- sections
def exact_vs_sparse(data: DogData, sizes: Sequence[int], *, M: int = 100, q: int = 3, iters: int = 30,
                    exact_train_max: int = 2000, exact_grad_max: int = 8000, device: Any = "cpu",
                    dtype: torch.dtype = torch.float64, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """One-node GPLVM, exact vs sparse (VFE, M inducing); see the module docstring. Per-frame objectives."""
    D = data.Y.shape[1]
    out = []
    log(f"[exact vs sparse] one node, q = {q}, D = {D}, VFE with M = {M}; objectives are per frame; "
        f"{iters} L-BFGS steps")
    log(f"{'N':>6} {'t_eval exact':>12} {'t_eval sparse':>13} {'ratio':>7} | {'f0 exact':>9} {'f0 bound':>9} | "
        f"{'t_train sp':>10} {'bound':>8} {'exact@sp':>8} | {'t_train ex':>10} {'exact':>8} {'ratio t':>7}")
    for N in sizes:
        rows = even_rows(data.Y.shape[0], N)
        sp = _model(flat_spec(D, q, M), data, rows, device, dtype)
        ex = _model(flat_spec(D, q), data, rows, device, dtype)
        row: dict[str, Any] = {"N": N, "M": M}
        row["t_eval_sparse"] = eval_grad_seconds(sp, reps=3)
        row["t_eval_exact"] = eval_grad_seconds(ex, reps=3 if N <= 2000 else 1) if N <= exact_grad_max else math.nan
        row["f0_exact"] = objective(ex) / N
        row["f0_bound"] = objective(sp) / N
        row["t_train_sparse"], st = train_seconds(sp, iters)
        row["bound"] = st.objective / N
        row["exact_at_sparse"] = objective(exact_twin(sp, flat_spec(D, q))) / N
        row["t_train_exact"] = row["exact_trained"] = math.nan
        if N <= exact_train_max:
            row["t_train_exact"], st = train_seconds(ex, iters)
            row["exact_trained"] = st.objective / N
        del ex
        out.append(row)
        log(f"{N:>6} {row['t_eval_exact']:>12.3f} {row['t_eval_sparse']:>13.3f} "
            f"{row['t_eval_exact'] / row['t_eval_sparse']:>7.1f} | {row['f0_exact']:>9.3f} {row['f0_bound']:>9.3f} | "
            f"{row['t_train_sparse']:>10.1f} {row['bound']:>8.3f} {row['exact_at_sparse']:>8.3f} | "
            f"{row['t_train_exact']:>10.1f} {row['exact_trained']:>8.3f} "
            f"{row['t_train_exact'] / row['t_train_sparse']:>7.1f}")
    return out


def scaling(data: DogData, sparse_sizes: Sequence[int], exact_sizes: Sequence[int], *, M: int = 100, q: int = 3,
            steps: int = 3, device: Any = "cpu", dtype: torch.dtype = torch.float64,
            log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Dog tree training time vs N: seconds per evaluation and per L-BFGS step, sparse and exact."""
    out = []
    log(f"[scaling] dog tree (9 nodes, q = {q}); sparse nodes VFE with M = {M}; {steps} L-BFGS steps per size")
    log(f"{'kind':>6} {'N':>6} {'t_init':>7} {'t_eval':>8} {'t_step':>8} {'evals/step':>10} {'us/frame/step':>13}")
    for kind, sizes in (("sparse", sparse_sizes), ("exact", exact_sizes)):
        ns, te, tsx = [], [], []
        for N in sizes:
            rows = even_rows(data.Y.shape[0], N)
            sync(device)
            t = time.perf_counter()
            model = _model(dog_spec(data.part_columns, q, M if kind == "sparse" else None), data, rows, device, dtype)
            sync(device)
            t_init = time.perf_counter() - t
            t_eval = eval_grad_seconds(model, reps=3 if (kind == "sparse" or N <= 1000) else 1)
            t_train, st = train_seconds(model, steps)
            row = {"kind": kind, "N": N, "M": M if kind == "sparse" else None, "t_init": t_init, "t_eval": t_eval,
                   "t_step": t_train / max(st.step, 1), "evals_per_step": st.evaluations / max(st.step, 1)}
            out.append(row)
            ns.append(N)
            te.append(t_eval)
            tsx.append(row["t_step"])
            log(f"{kind:>6} {N:>6} {t_init:>7.2f} {t_eval:>8.3f} {row['t_step']:>8.3f} {row['evals_per_step']:>10.2f} "
                f"{1e6 * row['t_step'] / N:>13.1f}")
            del model
        if ns:
            log(f"  {kind}: eval time vs N: {_slopes(ns, te)}")
            log(f"  {kind}: step time vs N: {_slopes(ns, tsx)}")
    return out


def throughput(data: DogData, sparse_sizes: Sequence[int], exact_sizes: Sequence[int], *, M: int = 100, q: int = 3,
               train_steps: int = 2, queries: int = 200, project_iters: int = 20, decode_batch: int = 4096,
               device: Any = "cpu", dtype: torch.dtype = torch.float64,
               log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Fitting new frames vs the number of training frames: projection and decoding throughput."""
    out = []
    log(f"[throughput] dog tree; project {queries} held-out frames (starts=1, {project_iters} L-BFGS iterations, "
        f"all latents free) and decode {decode_batch} root latents (mean + variance); frames/s")
    log(f"{'kind':>6} {'N':>6} {'project f/s':>11} {'decode f/s':>11} {'proj RMSE':>9}")
    gen = torch.Generator(device="cpu").manual_seed(0)
    for kind, sizes in (("sparse", sparse_sizes), ("exact", exact_sizes)):
        for N in sizes:
            total = data.Y.shape[0]
            rows = even_rows(total, N)
            qrows = held_out_rows(total, rows, queries)
            model = _model(dog_spec(data.part_columns, q, M if kind == "sparse" else None), data, rows, device, dtype)
            model.fit(max_iter=train_steps)
            model.posteriors()  # cached factors are part of training, not of fitting
            Yq = torch.as_tensor(data.Y[qrows], dtype=dtype, device=device)
            t_proj = seconds(lambda m=model, Yq=Yq: m.project(Yq, starts=1, max_iter=project_iters), device, reps=1)
            proj = model.project(Yq, starts=1, max_iter=project_iters)
            rmse = float((proj.mean - Yq).pow(2).mean().sqrt())
            z = torch.randn(decode_batch, q, generator=gen, dtype=dtype).to(device)
            with torch.no_grad():
                t_dec = seconds(lambda m=model, z=z: m.decode(z), device, reps=3)
            row = {"kind": kind, "N": N, "project_fps": len(qrows) / t_proj, "decode_fps": decode_batch / t_dec,
                   "project_rmse": rmse}
            out.append(row)
            log(f"{kind:>6} {N:>6} {row['project_fps']:>11.1f} {row['decode_fps']:>11.0f} {rmse:>9.4f}")
            del model
    return out


def gpy_comparison(data: DogData, sizes: Sequence[int], *, M: int = 100, q: int = 3, iters: int = 30,
                   threads: int = 1, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """This library's sparse GPLVM vs GPy's SparseGPLVM and BayesianGPLVM (CPU, float64, same start)."""
    import GPy  # noqa: F401  (loads scipy's own OpenBLAS, which a thread limit set before does not reach)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(threads):
        return _gpy_comparison(data, sizes, M=M, q=q, iters=iters, log=log)


def _gpy_comparison(data: DogData, sizes: Sequence[int], *, M: int, q: int, iters: int,
                    log: Callable[[str], None]) -> list[dict[str, Any]]:
    import GPy

    D = data.Y.shape[1]
    out = []
    log(f"[gpy] one node, q = {q}, D = {D}, M = {M}, no prior on X, no scaling: same data, X, Z and hyperparameters "
        f"at the start; {iters} iterations (GPy: max_iters = {iters}, which caps its evaluations too)")
    log(f"{'N':>6} {'model':>14} {'f0':>10} {'t_eval':>8} {'ratio':>6} | {'t_train':>8} {'iters':>5} {'evals':>5} "
        f"{'final/N':>9} {'RMSE':>7}")
    for N in sizes:
        rows = even_rows(data.Y.shape[0], N)
        Y = data.Y[rows]
        Y = Y - Y.mean(0)
        ours = HGPLVM(flat_spec(D, q, M, root_prior="none"), Y, scaling="none", lengthscale_prior=None)
        node = ours.nodes["root"]
        var = float(node.outputscale.detach())
        node.jitter = 1e-8 / var  # GPy's VarDTC: an absolute 1e-8 on K_mm
        X0, Z0, noise = node.X.detach().numpy().copy(), node.inducing.detach().numpy().copy(), float(node.noise)

        def kern(var: float = var) -> Any:
            return GPy.kern.RBF(q, variance=var, lengthscale=np.ones(q), ARD=True)

        sgp = GPy.models.SparseGPLVM(Y, q, X=X0.copy(), kernel=kern(), num_inducing=M)
        sgp.Z[:] = Z0
        sgp.likelihood.variance = noise
        bgp = GPy.models.BayesianGPLVM(Y, q, X=X0.copy(), X_variance=np.full((N, q), 0.1), kernel=kern(),
                                       Z=Z0.copy(), num_inducing=M)
        bgp.likelihood.variance = noise
        t_ours = eval_grad_seconds(ours, reps=3)
        f0_ours = objective(ours)
        res: dict[str, Any] = {"N": N}
        for name, m in (("GPy SparseGPLVM", sgp), ("GPy BayesianGPLVM", bgp)):
            x = m.optimizer_array.copy()
            res[name] = {"f0": float(np.asarray(m.log_likelihood()).sum()),
                         "t_eval": seconds(lambda m=m, x=x: m._objective_grads(x), "cpu", reps=3)}
        t, st = train_seconds(ours, iters)
        with torch.no_grad():
            mean, _ = node.predict(ours.posteriors()["root"], node.X, with_var=False)
        res["ours"] = {"f0": f0_ours, "t_eval": t_ours, "t_train": t, "iters": st.step, "evals": st.evaluations,
                       "final": st.objective, "rmse": float((mean - ours.Yn).pow(2).mean().sqrt())}
        for name, m in (("GPy SparseGPLVM", sgp), ("GPy BayesianGPLVM", bgp)):
            t0 = time.perf_counter()
            m.optimize("lbfgsb", max_iters=iters)
            res[name]["t_train"] = time.perf_counter() - t0
            run = m.optimization_runs[-1]
            res[name]["evals"] = int(getattr(run, "funct_eval", -1))
            res[name]["iters"] = None
            res[name]["final"] = float(np.asarray(m.log_likelihood()).sum())
            Xm = np.asarray(m.X.mean) if m is bgp else np.asarray(m.X)  # BayesianGPLVM: the posterior means
            res[name]["rmse"] = float(np.sqrt(((np.asarray(m.predict(Xm)[0]) - Y) ** 2).mean()))
        out.append(res)
        for name in ("ours", "GPy SparseGPLVM", "GPy BayesianGPLVM"):
            r = res[name]
            label = "hgplvm VFE" if name == "ours" else name.removeprefix("GPy ")
            it = "" if r["iters"] is None else r["iters"]
            log(f"{N:>6} {label:>14} {r['f0'] / N:>10.4f} {r['t_eval']:>8.3f} {r['t_eval'] / t_ours:>6.2f} | "
                f"{r['t_train']:>8.1f} {it!s:>5} {r['evals']:>5} {r['final'] / N:>9.4f} {r['rmse']:>7.4f}")
        log(f"       start objectives hgplvm VFE vs GPy SparseGPLVM: relative difference "
            f"{abs(f0_ours - res['GPy SparseGPLVM']['f0']) / abs(f0_ours):.1e}")
    return out


# ---------------------------------------------------------------------------------------------- main
def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v.strip()]


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sections", default="exact,scaling,throughput,gpy")
    ap.add_argument("--data", default="mann", choices=("mann", "gaits"))
    ap.add_argument("--M", type=int, default=100, help="inducing points per sparse node")
    ap.add_argument("--exact-sizes", default="1000,2000,4000,8000")
    ap.add_argument("--exact-train-max", type=int, default=2000)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--scaling-sparse", default="1000,2000,4000,8000,16000,32000")
    ap.add_argument("--scaling-exact", default="250,500,1000")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--throughput-sparse", default="1000,4000,16000")
    ap.add_argument("--throughput-exact", default="500,1000,2000")
    ap.add_argument("--throughput-steps", type=int, default=2)
    ap.add_argument("--gpy-sizes", default="1000,4000")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])  # import torch._dynamo outside the timings
    dtype = getattr(torch, args.dtype)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    t0 = time.perf_counter()
    data = load_dog_features(args.data)
    print(f"data: {data.description} (read + features {time.perf_counter() - t0:.1f} s)")
    print(f"torch {torch.__version__}, {args.threads} thread(s), device {args.device}, {args.dtype}")
    with threadpool_limits(args.threads):
        for s in sections:
            t = time.perf_counter()
            if s == "exact":
                exact_vs_sparse(data, _ints(args.exact_sizes), M=args.M, iters=args.iters,
                                exact_train_max=args.exact_train_max, device=args.device, dtype=dtype)
            elif s == "scaling":
                scaling(data, _ints(args.scaling_sparse), _ints(args.scaling_exact), M=args.M, steps=args.steps,
                        device=args.device, dtype=dtype)
            elif s == "throughput":
                throughput(data, _ints(args.throughput_sparse), _ints(args.throughput_exact), M=args.M,
                           train_steps=args.throughput_steps, device=args.device, dtype=dtype)
            elif s == "gpy":
                gpy_comparison(data, _ints(args.gpy_sizes), M=args.M, iters=args.iters, threads=args.threads)
            else:
                raise SystemExit(f"unknown section {s!r}")
            print(f"  (section {s}: {time.perf_counter() - t:.0f} s; peak RSS so far {peak_rss_gib():.2f} GiB)",
                  flush=True)


if __name__ == "__main__":
    main()
