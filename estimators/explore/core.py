"""The model side of the explorer: moving latents through the tree, decoding, poses, and the precomputation.

Nothing here imports Dash; the callbacks in :mod:`estimators.explore.app` are thin over :class:`Explorer`,
so the unit tests check the decoding against :meth:`hgplvm.HGPLVM.decode` without a browser.

The three operations of a click
-------------------------------
* **Down** (:meth:`Explorer.move`): the clicked node's latent takes the new values on the shown dimensions
  (its other dimensions keep theirs); every node below it takes its parent's GP posterior mean
  (:meth:`hgplvm.HGPLVM.children_means`), which is the tree's decoding; nodes elsewhere keep their latents.
* **Up** (:meth:`Explorer.explain`): for each ancestor, the latent that best explains its children's
  latents (the clicked child's new one, its siblings' current ones): the maximum over the ancestor's
  training latents and its shading grid of ``log N(t | mean(x), var(x) + noise)`` (plus the ``N(0, I)``
  prior at a root whose prior is normal), refined by a few Gauss-Newton steps on the mean with the
  variance held at the candidate's (kept when it improves that objective; no ``O(n^2)`` variance is
  computed per click); then the same for the grandparent with that latent in place of the
  parent's, up to the root. The map of the same log density over the ancestor's plane is returned too.
  Ancestors are shown, not moved.
* **Pose** (:meth:`Explorer.decode`, :meth:`Explorer.pose`): every leaf's latent gives its columns'
  posterior mean and variance (:meth:`hgplvm.HGPLVM.decode_latents`); the skeleton turns the mean into
  joints (features -> rotations -> forward kinematics, heading frame, metres) and ``spread_samples``
  fixed draws of the columns from ``N(mean, var)`` give each joint's spread: the root mean square
  distance of the drawn joints from their mean. The spread is conditional on the leaf latents (as
  :class:`hgplvm.Decoded`'s variance is): it is the leaves' own predictive variance carried to joints.

Precomputed at start: the posteriors (Cholesky factor, ``alpha``, inverse) of every node (the model's
cache), each internal node's predictive mean and variance at its own training latents (closed form for an
exact node: ``mean = T - s alpha``, ``var = s - s^2 diag((K + sI)^-1)``), and per node and pair of shown
dimensions the grid of predictive variances (and, for internal nodes, means) behind the panels.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel

from hgplvm import HGPLVM
from hgplvm.node import LatentNode
from hgplvm.plot import latent_grid_variance, relevant_dims

__all__ = ["Explorer", "Source", "Grid", "Explanation", "Pose", "load_model"]

State = dict[str, np.ndarray]


@dataclass(frozen=True)
class Source:
    """Frames to walk with the slider: a training clip, a projected clip or a fit.

    Attributes
    ----------
    name, kind
        Label, and ``"train"``, ``"clip"`` or ``"fit"``.
    latents : dict str -> (T, q)
        Latents per frame; nodes missing here follow their parents' means.
    features : (T, D) or None
        The data of each frame in the model's units (the training rows, a clip's features), drawn as the
        grey "data" pose (or columns) beside the decoded one.
    fit_joints, observed : (T, P, 3) or None
        A fit's camera-space joints, and the observed joints it was fitted to (``--fit`` / ``--joints``).
    rotation : (T, 3, 3) or None
        A fit's model-to-camera rotations (the fit view turns the model's up axis up).
    frames : (T,) int
        Frame numbers shown on the slider (training frame index, clip frame, fit frame).
    """

    name: str
    kind: str
    latents: dict[str, np.ndarray]
    features: np.ndarray | None = None
    fit_joints: np.ndarray | None = None
    observed: np.ndarray | None = None
    frames: np.ndarray | None = None
    rotation: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(next(iter(self.latents.values())).shape[0])


@dataclass(frozen=True)
class Grid:
    """One node's panel grid on two shown dimensions (others at the mean of its training latents).

    ``xs`` (G,), ``ys`` (G,); ``shade`` (G, G) the posterior over prior variance of the node's GP
    (``[iy, ix]``, 0 pinned by data, 1 unknown); ``mean`` (G*G, d) and ``var`` (G*G,) (with the node's
    noise) for internal nodes' likelihood maps, else None.
    """

    dims: tuple[int, int]
    xs: np.ndarray
    ys: np.ndarray
    shade: np.ndarray
    points: torch.Tensor
    mean: torch.Tensor | None
    var: torch.Tensor | None


@dataclass(frozen=True)
class Explanation:
    """Where an ancestor best explains its children's latents: the latent (q,), the log density there (at
    the variance of the best candidate, see :meth:`Explorer.best_latent`) and the log density map (G, G)
    over its grid (``None`` for a grid without means)."""

    latent: np.ndarray
    log_density: float
    grid_map: np.ndarray | None


@dataclass(frozen=True)
class Pose:
    """Joints ``(P, 3)`` metres (heading frame; joints then end sites), per-joint spread ``(P,)`` metres,
    and the bones as index pairs ``(B, 2)``."""

    joints: np.ndarray
    spread: np.ndarray
    bones: np.ndarray


def load_model(path: str | Path) -> tuple[HGPLVM, Any, dict[str, Any]]:
    """``(model, layout or None, info)`` of a model file: a dog bundle (:class:`estimators.DogModel`,
    with its skeleton) or a plain :class:`hgplvm.HGPLVM` file (no skeleton: columns are shown)."""
    from ..dog import DogModel, ModelBundleError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no model file at {path}")
    try:
        dm = DogModel.load(path)
    except ModelBundleError as e:
        if "no skeleton/feature layout" not in str(e):
            raise
        return HGPLVM.load(path), None, {}
    if not isinstance(dm.prior, HGPLVM):
        raise ValueError(f"{path}: a {dm.kind!r} prior has no latent tree to explore (need an H-GPLVM)")
    return dm.prior, dm.layout, dm.info


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64, copy=False)


class _NodeEval:
    """A trained node's predictive mean ``(B, d)``, variance ``(B,)`` and mean Jacobian at a few points.

    Exact RBF nodes (the default kernel) are evaluated directly from precomputed ``X / lengthscale``,
    ``alpha`` and ``(K + s I)^-1``: one ``exp`` and two small products per call, no gpytorch dispatch
    (which costs more than the arithmetic at one point). Other nodes fall back to
    :meth:`hgplvm.LatentNode.predict`. Checked against ``predict`` in the tests.
    """

    def __init__(self, model: HGPLVM, name: str, post: Any) -> None:
        node = model.nodes[name]
        self.node, self.post = node, post
        k = node.kernel
        self.fast = (node.kernel_name == "rbf" and type(node) is LatentNode
                     and isinstance(k, ScaleKernel) and type(k.base_kernel) is RBFKernel)
        with torch.no_grad():
            self.noise = node.noise.detach().clone()
            if self.fast:
                ls = node.lengthscale.detach().reshape(-1)
                self.inv_ls2 = 1.0 / (ls * ls)
                self.Xs = post.X / ls
                self.sq = (self.Xs * self.Xs).sum(-1)
                self.inv_ls = 1.0 / ls
                self.os = k.outputscale.detach().clone()
                self.alpha = post.alpha
                self.Kinv = post.Kinv

    def _k(self, x: torch.Tensor) -> torch.Tensor:
        xs = x * self.inv_ls
        d2 = ((xs * xs).sum(-1, keepdim=True) + self.sq[None] - 2.0 * xs @ self.Xs.T).clamp_min(0.0)
        return self.os * torch.exp(-0.5 * d2)  # (B, n)

    def predict(self, x: torch.Tensor, with_var: bool = True,
                include_noise: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not self.fast:
            return self.node.predict(self.post, x, with_var=with_var, include_noise=include_noise)
        k = self._k(x)
        mean = k @ self.alpha
        if not with_var:
            return mean, None
        var = (self.os - ((k @ self.Kinv) * k).sum(-1)).clamp_min(1e-12)
        return mean, (var + self.noise if include_noise else var)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``d mean / d x`` (d, q) at one point x (q,)."""
        if not self.fast:
            return torch.autograd.functional.jacobian(
                lambda z: self.node.predict(self.post, z[None], with_var=False)[0][0], x.detach())
        k = self._k(x[None])[0]  # (n,)
        W = k[:, None] * (self.post.X - x[None]) * self.inv_ls2  # (n, q): d k_i / d x
        return self.alpha.T @ W


class Explorer:
    """Interactive state of one model: what every callback of the app calls.

    Parameters
    ----------
    model
        A trained :class:`hgplvm.HGPLVM` (any tree, one or several roots).
    layout
        The :class:`skeleton.features.FeatureLayout` of its columns, or None (a model without a skeleton:
        the app shows decoded columns).
    grid_size
        Grid points per axis of the panels' shading and likelihood maps.
    spread_samples
        Fixed draws of the leaf columns behind the per-joint spread (0: no spread).
    refine_steps
        Gauss-Newton steps of the upward explanation (0: best candidate only).
    seed
        Seed of the fixed draws.
    """

    def __init__(self, model: HGPLVM, layout: Any = None, *, info: Mapping[str, Any] | None = None,
                 grid_size: int = 40, spread_samples: int = 64, refine_steps: int = 3, seed: int = 0) -> None:
        if not isinstance(model, HGPLVM):
            raise ValueError(f"the explorer needs an hgplvm.HGPLVM, got {type(model).__name__}")
        if grid_size < 4:
            raise ValueError(f"grid_size must be >= 4, got {grid_size}")
        if layout is not None and layout.num_columns != model.num_columns:
            raise ValueError(f"the layout has {layout.num_columns} columns, the model {model.num_columns}")
        self.model, self.layout = model, layout
        self.info = dict(info or {})
        self.grid_size, self.refine_steps = int(grid_size), int(refine_steps)
        self.lock = threading.RLock()
        spec = model.spec
        self.order: list[str] = list(spec.top_down())
        self.roots: tuple[str, ...] = tuple(spec.roots)
        self.leaves: tuple[str, ...] = tuple(spec.leaves)
        self.children: dict[str, tuple[str, ...]] = {n: tuple(spec[n].children) for n in self.order}
        self.parent: dict[str, str] = {c: n for n in self.order for c in self.children[n]}
        self.q: dict[str, int] = {n: int(model.nodes[n].latent_dim) for n in self.order}
        self.depth: dict[str, int] = {}
        for n in self.order:
            self.depth[n] = 0 if n not in self.parent else self.depth[self.parent[n]] + 1
        self.default_dims = {n: self._pad_dims(relevant_dims(model, n, 2)) for n in self.order}
        with torch.no_grad():
            self.posts = model.posteriors()
            self.train = {n: _np(x) for n, x in model.latents.items()}
            self.evals = {n: _NodeEval(model, n, self.posts[n]) for n in self.order}
            cols = torch.cat([model.leaf_columns(leaf) for leaf in self.leaves])
            self._col_order = torch.argsort(cols)
            self._Y_scale = model.Y_scale.detach().clone()
            self._Y_mean = model.Y_mean.detach().clone()
        self.frame_rows = {n: (np.arange(model.num_frames) if spec[n].rows is None
                               else np.asarray(spec[n].rows, dtype=np.int64)) for n in self.order}
        self.sequences = model.sequences.detach().cpu().numpy().astype(np.int64)
        self._train_pred = {n: self._training_prediction(n) for n in self.order if self.children[n]}
        self._grids: dict[tuple[str, tuple[int, int]], Grid] = {}
        self._eps: torch.Tensor | None = None
        if layout is not None and spread_samples > 0:
            g = torch.Generator().manual_seed(seed)
            self._eps = torch.randn(spread_samples, model.num_columns, generator=g, dtype=torch.float64)
        if layout is not None:
            sk = layout.skeleton
            bones = [(int(sk.parents[j]), j) for j in range(1, sk.num_joints)]
            bones += [(int(p), sk.num_joints + e) for e, p in enumerate(sk.end_site_parents.tolist())]
            self.bones = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
        self.sources: list[Source] = self._training_sources()
        self.timings = Timings()

    # ------------------------------------------------------------------ structure
    def _pad_dims(self, dims: Sequence[int]) -> tuple[int, int]:
        d = tuple(int(v) for v in dims)
        return (d[0], d[1]) if len(d) >= 2 else (d[0], d[0])

    def check_dims(self, node: str, dims: Sequence[int] | None) -> tuple[int, int]:
        """Validated pair of shown dimensions of ``node`` (None: the two most relevant)."""
        self._check_node(node)
        if dims is None:
            return self.default_dims[node]
        d = tuple(int(v) for v in dims)
        q = self.q[node]
        if len(d) != 2 or not all(0 <= v < q for v in d) or (q > 1 and d[0] == d[1]):
            raise ValueError(f"dims of node {node!r} must be two different dimensions in 0..{q - 1}, got {dims}")
        return d[0], d[1]

    def _check_node(self, node: str) -> None:
        if node not in self.q:
            raise ValueError(f"no node named {node!r}; nodes: {self.order}")

    def below(self, node: str) -> list[str]:
        """Nodes strictly below ``node``, parents before children."""
        keep = set(self.children[node])
        out = []
        for n in self.order:
            if n in keep:
                out.append(n)
                keep.update(self.children[n])
        return out

    def ancestors(self, node: str) -> list[str]:
        """Parent, grandparent, ... up to the root."""
        out = []
        while node in self.parent:
            node = self.parent[node]
            out.append(node)
        return out

    # ------------------------------------------------------------------ precomputation
    def _training_prediction(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive mean (n, d) and variance with noise (n,) of internal node ``name`` at its training
        latents (closed form for an exact node; batched prediction otherwise)."""
        node = self.model.nodes[name]
        post = self.posts[name]
        with torch.no_grad():
            s = node.noise.detach()
            if type(node) is LatentNode and post.X.shape[0] == post.alpha.shape[0]:
                T = self.model._targets(name).detach()
                mean = T - s * post.alpha
                return mean, node.training_variance(post)
            X = self.model.nodes[name].X.detach()
            ms, vs = [], []
            for i in range(0, X.shape[0], 256):
                m, v = node.predict(post, X[i:i + 256], with_var=True, include_noise=True)
                ms.append(m)
                vs.append(v)
            return torch.cat(ms), torch.cat(vs)

    def grid(self, node: str, dims: Sequence[int] | None = None) -> Grid:
        """The panel grid of ``node`` on ``dims`` (cached; computed on first use)."""
        d = self.check_dims(node, dims)
        key = (node, d)
        with self.lock:
            if key not in self._grids:
                self._grids[key] = self._make_grid(node, d)
            return self._grids[key]

    def precompute(self) -> None:
        """Every node's grid on its default dimensions."""
        for n in self.order:
            self.grid(n)

    def _make_grid(self, name: str, dims: tuple[int, int]) -> Grid:
        model, G = self.model, self.grid_size
        node = model.nodes[name]
        X = node.X.detach()
        q = X.shape[1]
        if q == 1 or dims[0] == dims[1]:
            lo, hi = float(X[:, dims[0]].min()), float(X[:, dims[0]].max())
            pad = 0.15 * max(hi - lo, 1e-6)
            xs = np.linspace(lo - pad, hi + pad, G)
            ys = np.array([-1.0, 1.0])
            pts = X.mean(0).expand(G, q).clone()
            pts[:, dims[0]] = torch.as_tensor(xs, dtype=X.dtype)
            with torch.no_grad():
                m, v = node.predict(self.posts[name], pts, with_var=True)
                kss = node.kernel(pts, diag=True).clamp_min(1e-12)
            shade = np.tile(_np((v / kss).clamp(0, 1)), (2, 1))
            pts = pts.repeat(2, 1)
            mean, var = (m.repeat(2, 1), (v + node.noise.detach()).repeat(2)) if self.children[name] else (None, None)
            return Grid(dims, xs, ys, shade, pts, mean, var)
        xs, ys, grid_var = latent_grid_variance(model, name, dims=dims, resolution=G, shade="variance")
        GX, GY = np.meshgrid(xs, ys)
        pts = X.mean(0).expand(G * G, q).clone()
        pts[:, dims[0]] = torch.as_tensor(GX.reshape(-1), dtype=X.dtype)
        pts[:, dims[1]] = torch.as_tensor(GY.reshape(-1), dtype=X.dtype)
        v = torch.as_tensor(grid_var.reshape(-1), dtype=X.dtype)
        with torch.no_grad():
            kss = node.kernel(pts, diag=True).clamp_min(1e-12)
            mean = None
            if self.children[name]:
                mean, _ = node.predict(self.posts[name], pts, with_var=False)
        shade = _np((v / kss).clamp(0.0, 1.0)).reshape(G, G)
        vn = (v + node.noise.detach()) if self.children[name] else None
        return Grid(dims, xs, ys, shade, pts, mean, vn)

    # ------------------------------------------------------------------ sources
    def _training_sources(self) -> list[Source]:
        out = []
        for k in np.unique(self.sequences).tolist():
            frames = np.flatnonzero(self.sequences == k)
            lat = {}
            for n in self.order:
                rows = self.frame_rows[n]
                pos = np.searchsorted(rows, frames)
                if (pos < rows.size).all() and (rows[np.minimum(pos, rows.size - 1)] == frames).all():
                    lat[n] = self.train[n][pos]
            if not lat:
                continue
            feats = _np(self.model.Yn[frames] * self.model.Y_scale + self.model.Y_mean)
            out.append(Source(f"training clip {k} ({frames.size} frames)", "train", lat, feats, frames=frames))
        return out

    def add_source(self, src: Source) -> None:
        """Add a projected clip or a fit to walk (its latents must have the nodes' dimensions)."""
        for n, x in src.latents.items():
            self._check_node(n)
            if x.ndim != 2 or x.shape[1] != self.q[n]:
                raise ValueError(f"source {src.name!r}: latents of node {n!r} must be (T, {self.q[n]}), got {x.shape}")
            if not np.isfinite(x).all():
                raise ValueError(f"source {src.name!r}: latents of node {n!r} are not finite")
        if not src.latents:
            raise ValueError(f"source {src.name!r} has no latents")
        T = {x.shape[0] for x in src.latents.values()}
        if len(T) != 1:
            raise ValueError(f"source {src.name!r}: latents of different lengths {sorted(T)}")
        self.sources.append(src)

    def frame_state(self, source: int, frame: int) -> State:
        """Every node's latent at ``frame`` of source ``source``: the stored ones, the rest from their
        parents' means (a root the source lacks: zeros, its prior mean)."""
        src = self.sources[source]
        frame = int(np.clip(frame, 0, src.num_frames - 1))
        state: State = {}
        with self.lock, torch.no_grad():
            for n in self.order:
                if n in src.latents:
                    state[n] = np.array(src.latents[n][frame], dtype=np.float64)
                elif n in self.parent and self.parent[n] in state:
                    p = self.parent[n]
                    state[n] = self._children_of(p, state[p])[n]
                else:
                    state[n] = np.zeros(self.q[n])
        return state

    # ------------------------------------------------------------------ the tree
    def _children_of(self, name: str, x: np.ndarray) -> State:
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=self.model.dtype)[None]
        m, _ = self.evals[name].predict(xt, with_var=False)
        out, start = {}, 0
        for c in self.children[name]:
            out[c] = _np(m[0, start:start + self.q[c]]).copy()
            start += self.q[c]
        return out

    def initial_state(self) -> State:
        """Training frame 0's root latent(s), decoded down the tree."""
        return self.frame_state(0, 0) if self.sources else {n: np.zeros(self.q[n]) for n in self.order}

    def descend(self, state: Mapping[str, np.ndarray], node: str) -> State:
        """``state`` with every node below ``node`` set to its parent's GP mean."""
        out = {k: np.asarray(v, dtype=np.float64) for k, v in state.items()}
        with self.lock, torch.no_grad():
            for n in [node] + self.below(node):
                if self.children[n]:
                    out.update(self._children_of(n, out[n]))
        return out

    def move(self, state: Mapping[str, np.ndarray], node: str, values: Mapping[int, float]) -> State:
        """Set ``node``'s latent dimensions ``values`` (dim -> value), then decode everything below it."""
        self._check_node(node)
        x = np.array(state[node], dtype=np.float64)
        for d, v in values.items():
            if not 0 <= int(d) < self.q[node]:
                raise ValueError(f"node {node!r} has no latent dimension {d}")
            if not math.isfinite(float(v)):
                raise ValueError(f"latent value of node {node!r}, dimension {d} is not finite: {v}")
            x[int(d)] = float(v)
        new = dict(state)
        new[node] = x
        return self.descend(new, node)

    # ------------------------------------------------------------------ upwards
    def _log_density(self, name: str, mean: torch.Tensor, var: torch.Tensor, t: torch.Tensor,
                     x: torch.Tensor) -> torch.Tensor:
        d = t.shape[-1]
        ll = -0.5 * (((t - mean) ** 2).sum(-1) / var + d * torch.log(var) + d * math.log(2 * math.pi))
        if name in self.roots and self.model.spec.root_prior != "none":
            ll = ll - 0.5 * (x * x).sum(-1) - 0.5 * x.shape[-1] * math.log(2 * math.pi)
        return ll

    def best_latent(self, name: str, targets: np.ndarray, dims: Sequence[int] | None = None) -> Explanation:
        """The latent of internal node ``name`` that best explains ``targets`` (its children's latents
        concatenated, (d,)), and the log density map over its grid on ``dims``."""
        if not self.children[name]:
            raise ValueError(f"node {name!r} is a leaf: nothing below it to explain")
        ev = self.evals[name]
        with self.lock, torch.no_grad():
            t = torch.as_tensor(np.asarray(targets, dtype=np.float64), dtype=self.model.dtype)
            M, V = self._train_pred[name]
            Xt = torch.as_tensor(self.train[name], dtype=self.model.dtype)
            ll = self._log_density(name, M, V, t, Xt)
            i = int(torch.argmax(ll))
            best_x, best_ll, best_v = Xt[i], float(ll[i]), V[i]
            g = self.grid(name, dims)
            gmap = None
            if g.mean is not None and g.var is not None:  # set together (nodes with children)
                gll = self._log_density(name, g.mean, g.var, t, g.points)
                gmap = _np(gll).reshape(g.shade.shape)
                j = int(torch.argmax(gll))
                if float(gll[j]) > best_ll:
                    best_x, best_ll, best_v = g.points[j], float(gll[j]), g.var[j]
        x = best_x.clone()
        for _ in range(self.refine_steps):
            x = self._gauss_newton(name, x, t, best_v)
        with self.lock, torch.no_grad():  # compare at the held variance: no O(n^2) variance per click
            m, _ = ev.predict(x[None], with_var=False)
            ll_x = float(self._log_density(name, m[0], best_v, t, x))
        if not ll_x >= best_ll:
            x, ll_x = best_x, best_ll
        return Explanation(_np(x), ll_x, gmap)

    def _gauss_newton(self, name: str, x: torch.Tensor, t: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """One damped Gauss-Newton step on ``|t - mean(x)|^2 / var (+ |x|^2 at a normal root)`` with the
        variance held at ``var``."""
        ev = self.evals[name]
        with self.lock, torch.no_grad():
            J = ev.jacobian(x)  # (d, q)
            m, _ = ev.predict(x[None], with_var=False)
            r = t - m[0]
            A = J.T @ J / var
            b = J.T @ r / var
            eye = torch.eye(A.shape[0], dtype=A.dtype)
            if name in self.roots and self.model.spec.root_prior != "none":
                A = A + eye
                b = b - x
            A = A + 1e-3 * (1e-9 + A.diagonal().mean()) * eye
            step = torch.linalg.solve(A, b)
        return (x + step).detach()

    def explain(self, state: Mapping[str, np.ndarray], node: str,
                dims: Mapping[str, Sequence[int]] | None = None) -> dict[str, Explanation]:
        """For each ancestor of ``node``: where it best explains the latents below it (see the module
        docstring); ``dims`` picks each ancestor's map plane (default: its most relevant two)."""
        self._check_node(node)
        dims = dims or {}
        out: dict[str, Explanation] = {}
        lat = {k: np.asarray(v, dtype=np.float64) for k, v in state.items()}
        for a in self.ancestors(node):
            t = np.concatenate([lat[c] for c in self.children[a]])
            e = self.best_latent(a, t, dims.get(a))
            out[a] = e
            lat[a] = e.latent
        return out

    # ------------------------------------------------------------------ decoding and poses
    def decode(self, state: Mapping[str, np.ndarray], *, with_var: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Leaf columns' posterior mean and variance ``(D,)`` (the model's units) from the leaves' latents,
        as :meth:`hgplvm.HGPLVM.decode_latents` computes them (the leaf noise included). The mean costs
        ``O(n (q + d))`` per leaf, the variance ``O(n^2)``: ``with_var=False`` skips it (variance None)."""
        means, vars_ = [], []
        with self.lock, torch.no_grad():
            for leaf in self.leaves:
                x = torch.as_tensor(np.asarray(state[leaf], dtype=np.float64), dtype=self.model.dtype)[None]
                m, v = self.evals[leaf].predict(x, with_var=with_var, include_noise=True)
                means.append(m[0])
                if v is not None:
                    vars_.append(v[0].expand(m.shape[-1]))
            mean = torch.cat(means)[self._col_order] * self._Y_scale + self._Y_mean
            var = torch.cat(vars_)[self._col_order] * self._Y_scale**2 if with_var else None
        return _np(mean), (None if var is None else _np(var))

    def joints(self, features: np.ndarray) -> np.ndarray:
        """Joints then end sites ``(..., P, 3)`` metres (heading frame) of feature rows ``(..., D)``."""
        if self.layout is None:
            raise ValueError("this model has no skeleton (a plain HGPLVM file): no joints")
        from skeleton import forward_kinematics

        with torch.no_grad():
            R, t = self.layout.from_features(torch.as_tensor(np.asarray(features, dtype=np.float64)))
            P = forward_kinematics(self.layout.skeleton, R, t, include_end_sites=True)
        return _np(P)

    def pose(self, mean: np.ndarray, var: np.ndarray | None = None) -> Pose:
        """Joints of the mean columns and each joint's spread under the columns' variance (see the module
        docstring); ``var`` None (or no fixed draws): the spread is zeros."""
        if self._eps is None or var is None:
            J = self.joints(mean)
            return Pose(J, np.zeros(J.shape[0]), self.bones)
        m = torch.as_tensor(mean, dtype=torch.float64)
        s = torch.as_tensor(np.sqrt(np.maximum(var, 0.0)), dtype=torch.float64)
        draws = torch.cat([m[None], m + s * self._eps])
        P = self.joints(_np(draws))
        J, S = P[0], P[1:]
        spread = np.sqrt(((S - S.mean(0)) ** 2).sum(-1).mean(0))
        return Pose(J, spread, self.bones)

    def motion(self, features: np.ndarray, fps: float = 30.0, name: str = "explore") -> Any:
        """A one-frame :class:`skeleton.Motion` of a feature row ``(D,)`` (heading frame), for BVH export."""
        if self.layout is None:
            raise ValueError("this model has no skeleton (a plain HGPLVM file): nothing to write as BVH")
        from skeleton import Motion

        with torch.no_grad():
            R, t = self.layout.from_features(torch.as_tensor(np.asarray(features, dtype=np.float64)[None]))
        return Motion(self.layout.skeleton, _np(R), _np(t), None, fps=fps, name=name)

    def bvh_text(self, state: Mapping[str, np.ndarray]) -> str:
        """The decoded pose of ``state`` as the text of a one-frame BVH file (centimetres, as MANN's)."""
        from skeleton.bvh import format_bvh

        mean, _ = self.decode(state, with_var=False)
        return format_bvh(self.motion(mean), unit="cm")


# ---------------------------------------------------------------------------------------------- sources from files
def fit_source(explorer: Explorer, path: str | Path, joints: str | Path | None = None) -> Source:
    """A fit written by ``hgplvm fit --out FIT.npz`` as a source: its ``latent_<node>`` arrays (the decoded
    pose is the tree's at those latents, without the fit's feature residual ``latent_residual``), its
    camera-space ``joints``, and (``joints``: the file given to ``hgplvm fit --joints``) the observed ones."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no fit file at {path}")
    with np.load(path, allow_pickle=False) as f:
        keys = list(f.keys())
        lat = {k.removeprefix("latent_"): np.asarray(f[k], dtype=np.float64) for k in keys if k.startswith("latent_")}
        fitted = np.asarray(f["joints"], dtype=np.float64) if "joints" in f else None
        rotation = np.asarray(f["rotation"], dtype=np.float64) if "rotation" in f else None
    lat.pop("residual", None)  # the fit's feature residual (FitOptions.residual), not a node's latent
    unknown = sorted(set(lat) - set(explorer.q))
    if unknown:
        raise ValueError(f"{path}: latents of nodes {unknown} that the model does not have (nodes: {explorer.order}); "
                         "was it fitted with another model?")
    if not lat:
        raise ValueError(f"{path}: no latent_<node> arrays (keys {keys}); write it with `hgplvm fit --out`")
    observed = None
    if joints is not None:
        from ..joints_file import model_points, read_joints

        # in the skeleton's point order where the file names its points (as `hgplvm fit --joints` reads it)
        jf = read_joints(joints, *model_points(explorer.layout)) if explorer.layout is not None else read_joints(joints)
        observed = np.asarray(jf.joints, dtype=np.float64)
        T = next(iter(lat.values())).shape[0]
        if observed.ndim != 3 or observed.shape[0] != T or observed.shape[2] != 3:
            raise ValueError(f"{joints}: observed joints must be ({T}, P, 3) like the fit's frames, got {observed.shape}")
    src = Source(f"fit {path.name}", "fit", lat, None, fitted, observed,
                 frames=np.arange(next(iter(lat.values())).shape[0]), rotation=rotation)
    explorer.add_source(src)
    return src


def clip_sources(explorer: Explorer, folder: str | Path, *, every: int = 4, max_frames: int = 50,
                 progress: bool = False) -> list[Source]:
    """BVH clips of a folder projected into the model (every ``every``-th frame, at most ``max_frames``
    per clip; :meth:`hgplvm.HGPLVM.project` with all latents free) as sources, with their data pose."""
    from ..dog import read_motions

    if explorer.layout is None:
        raise ValueError("--clips needs a model with a skeleton (a dog model file)")
    if every < 1 or max_frames < 1:
        raise ValueError(f"every and max_frames must be >= 1, got {every}, {max_frames}")
    out = []
    for m in read_motions(folder, progress=progress):
        if not m.skeleton.same_topology(explorer.layout.skeleton):
            raise ValueError(f"clip {m.name!r} in {folder}: its skeleton differs from the model's")
        idx = np.arange(0, m.num_frames, every)[:max_frames]
        Y, _ = explorer.layout.to_features(m)
        Y = Y[idx]
        with explorer.lock:
            proj = explorer.model.project(Y, progress=progress)
        lat = {n: _np(v) for n, v in proj.latents.items()}
        src = Source(f"clip {m.name} ({idx.size} frames, every {every})", "clip", lat, Y, frames=idx)
        explorer.add_source(src)
        out.append(src)
    return out


@dataclass
class Timings:
    """Server-side callback times in milliseconds, by kind of event (kept for the benchmark)."""

    samples: dict[str, list[float]] = field(default_factory=dict)

    def add(self, kind: str, ms: float) -> None:
        self.samples.setdefault(kind, []).append(float(ms))
