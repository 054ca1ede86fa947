"""The hierarchical GPLVM: a tree of :class:`~hgplvm.node.LatentNode` s over one data matrix.

Objective (:meth:`HGPLVM.log_joint`, a *total* over frames, not per frame)::

    sum_i log p(T_i | X_i)            one exact GP density per node (leaf targets: its columns of Y,
                                      internal targets: the concatenated latents of its children)
  + sum_roots log p(X_root)           N(0, I), or a GP over time stamps, or nothing ("none")
  + sum_dyn log p(X_node)             optional GP dynamics of node latents within each sequence
                                      (option ``dynamics``, :mod:`hgplvm.dynamics`)
  + sum_i log p(theta_i)              optional kernel hyperpriors

Data are centred per column and, by default, each leaf is divided by the RMS of its centred columns
(``scaling="leaf"``), so that every body part enters on the same footing whatever its unit or column count.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gpytorch
import numpy as np
import torch

from ._modules import ModuleMap
from .data import as_real_tensor as _as_tensor
from .data import check_times, sequence_ids, standardise
from .node import LatentNode, NodePosterior
from .options import DEFAULT_OPTIONS, check_options
from .spec import TreeSpec

if TYPE_CHECKING:
    from .dynamics import DynamicsPosterior, GPDynamics

__all__ = ["HGPLVM", "Decoded", "DEFAULT_OPTIONS", "check_options"]


@dataclass(frozen=True)
class Decoded:
    """Result of decoding: leaf outputs in the units of Y.

    Attributes
    ----------
    mean : Tensor (B, D)
        Posterior mean of every data column.
    var : Tensor (B, D)
        Posterior variance of every column (the leaf GP's latent-function variance plus its noise, in Y's
        units squared), conditional on the parents' posterior-mean latents.
    latents : dict of str -> Tensor (B, q)
        The latent of every node used for decoding.
    """

    mean: torch.Tensor
    var: torch.Tensor
    latents: dict[str, torch.Tensor]


def _should_check(check: bool | None, latents: Any) -> bool:
    if check is not None:
        return bool(check)
    if not isinstance(latents, Mapping):
        return True
    return not any(isinstance(v, torch.Tensor) and v.requires_grad for v in latents.values())


class HGPLVM(gpytorch.Module):
    """Hierarchical GP latent variable model.

    Parameters
    ----------
    spec : TreeSpec or dict
        The tree (see :mod:`hgplvm.spec`).
    Y : array (N, D)
        Training data, one row per frame. Must be finite.
    times : array (N,), optional
        Frame time stamps (for the ``gp_time`` root prior).
    sequences : array (N,) of int, optional
        Sequence id per frame: the time prior treats different sequences as independent.
    init : {"pca", "none"}
        PCA initialisation bottom-up (leaves from their data, parents from children's initial latents).
    options : dict
        Overrides of :data:`DEFAULT_OPTIONS`.
    dtype, device
        float64 by default; everything follows ``device``.
    """

    # buffers, registered in __init__ (``times`` only with time stamps)
    Y_mean: torch.Tensor
    Y_scale: torch.Tensor
    Yn: torch.Tensor
    sequences: torch.Tensor
    times: torch.Tensor
    _dyn_cache: tuple[tuple[int, ...], dict[str, DynamicsPosterior]]

    def __init__(
        self,
        spec: TreeSpec | Mapping[str, Any],
        Y: Any,
        *,
        times: Any = None,
        sequences: Any = None,
        init: str = "pca",
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        seed: int = 0,
        **options: Any,
    ) -> None:
        super().__init__()
        if not isinstance(spec, TreeSpec):
            spec = TreeSpec.from_dict(spec)
        self.options = check_options(options)
        self.spec = spec
        Yt = _as_tensor(Y, dtype, device, "Y")
        if Yt.ndim != 2:
            raise ValueError(f"Y must be a 2-D array (frames, columns), got shape {tuple(Yt.shape)}")
        N, D = Yt.shape
        bad = ~torch.isfinite(Yt)
        if bad.any():
            r, c = (int(v) for v in bad.nonzero()[0])
            raise ValueError(f"Y contains {int(bad.sum())} non-finite values (first at row {r}, column {c})")
        spec.validate_columns(D)
        spec.validate_rows(N)
        qmax = max(n.latent_dim for n in spec.nodes)
        if N < max(3, qmax + 1):
            raise ValueError(f"too few frames: N = {N}, need at least max(3, largest latent_dim + 1) = {max(3, qmax + 1)}")
        mean, scale, Yn, self.constant_columns = standardise(Yt, spec, self.options["scaling"])
        self.register_buffer("Y_mean", mean)
        self.register_buffer("Y_scale", scale)
        self.register_buffer("Yn", Yn)
        self._times = None
        if times is not None:
            self.register_buffer("times", check_times(times, N, dtype, device))
            self._times = True
        seq = np.zeros(N, dtype=np.int64) if sequences is None else sequence_ids(sequences)
        if seq.shape[0] != N:
            raise ValueError(f"sequences must have {N} entries, got {seq.shape[0]}")
        self.register_buffer("sequences", torch.as_tensor(seq, device=device))
        if spec.root_prior == "gp_time" and times is None:
            raise ValueError("root_prior 'gp_time' needs frame time stamps: pass times=...")

        self.nodes: ModuleMap[LatentNode] = ModuleMap()
        roots = set(spec.roots)
        for ns in spec.nodes:
            n_rows = len(ns.rows) if ns.rows is not None else N
            node_cls: type[LatentNode] = LatentNode
            extra: dict[str, Any] = {}
            if ns.inducing is not None:
                from .sparse import SparseLatentNode

                node_cls, extra = SparseLatentNode, {"num_inducing": ns.inducing,
                                                     "method": self.options["sparse_method"]}
            self.nodes[ns.name] = node_cls(
                ns.name, n_rows, ns.latent_dim, kernel=ns.kernel, **extra,
                standardise=bool(self.options["standardise_latents"]) and ns.name not in roots,
                noise=ns.noise, noise_floor=self.options["noise_floor"],
                lengthscale_floor=self.options["lengthscale_floor"],
                lengthscale_prior=self.options["lengthscale_prior"], dtype=dtype, device=device,
            )
        # index tensors as (non-persistent) buffers, so that model.to(...) moves them; model files unchanged
        self._row_nodes = tuple(ns.name for ns in spec.nodes if ns.rows is not None)
        for i, name in enumerate(self._row_nodes):
            self.register_buffer(f"_rows{i}", torch.as_tensor(spec[name].rows, device=device), persistent=False)
        for i, leaf in enumerate(spec.leaves):
            self.register_buffer(f"_cols{i}", torch.as_tensor(spec[leaf].columns, device=device), persistent=False)
        self._build_dynamics(seq, dtype, device)
        self._cache: tuple[tuple[int, ...], dict[str, NodePosterior]] | None = None
        if init == "pca":
            self.initialise_pca(seed=seed)
        elif init != "none":
            raise ValueError(f"init must be 'pca' or 'none', got {init!r}")

    # ------------------------------------------------------------------ structure
    @property
    def num_frames(self) -> int:
        return int(self.Yn.shape[0])

    @property
    def num_columns(self) -> int:
        return int(self.Yn.shape[1])

    @property
    def dtype(self) -> torch.dtype:
        return self.Yn.dtype

    @property
    def device(self) -> torch.device:
        return self.Yn.device

    def node(self, name: str) -> LatentNode:
        if name not in self.nodes:
            raise KeyError(f"no node named {name!r}; nodes: {list(self.nodes)}")
        return self.nodes[name]  # type: ignore[return-value]

    @property
    def latents(self) -> dict[str, torch.Tensor]:
        """Every node's effective latent positions (n_i, q_i), detached, by node name."""
        return {k: n.X.detach() for k, n in self.nodes.items()}

    def hyperparameters(self) -> dict[str, dict[str, torch.Tensor]]:
        """Every node's kernel hyperparameters and noise, by node name."""
        return {k: n.hyperparameters() for k, n in self.nodes.items()}

    def leaf_columns(self, name: str) -> torch.Tensor:
        """``(d,)`` int64: the columns of Y a leaf models."""
        leaves = self.spec.leaves
        if name not in leaves:
            raise KeyError(f"{name!r} is not a leaf; leaves: {list(leaves)}")
        return getattr(self, f"_cols{leaves.index(name)}")

    def node_rows(self, name: str) -> torch.Tensor | None:
        """``(n_i,)`` int64: the training frames a node's latents stand for, or None for every frame."""
        if name not in self._row_nodes:
            return None
        return getattr(self, f"_rows{self._row_nodes.index(name)}")

    def _apply(self, fn: Any, recurse: bool = True) -> HGPLVM:
        self._cache = None  # posteriors of the old tensors (device or dtype changes)
        self.__dict__.pop("_param_list", None)  # a conversion may replace the parameters
        return super()._apply(fn, recurse)

    def __getstate__(self) -> dict[str, Any]:
        """Pickling (and ``copy.deepcopy``) carries the attached encoders (:mod:`hgplvm.encoder` keeps them
        beside the model, not in its ``state_dict``): a model shipped to a worker process keeps them."""
        from .encoder import _ENCODERS

        state = super().__getstate__()
        state = dict(state if isinstance(state, dict) else self.__dict__)
        state["_attached_encoders"] = dict(_ENCODERS.get(self, {}))
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        from .encoder import _ENCODERS

        state = dict(state)
        encoders = state.pop("_attached_encoders", {})
        super().__setstate__(state)
        if encoders:
            _ENCODERS.setdefault(self, {}).update(encoders)

    def _targets(self, name: str, X: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        ns = self.spec[name]
        if ns.is_leaf:
            T = self.Yn[:, self.leaf_columns(name)]
        else:
            get = (lambda c: self.nodes[c].X) if X is None else (lambda c: X[c])
            T = torch.cat([get(c) for c in ns.children], dim=1)
        rows = self.node_rows(name)
        return T if rows is None else T[rows]

    # ------------------------------------------------------------------ dynamics
    def _build_dynamics(self, seq: np.ndarray, dtype: torch.dtype, device: Any) -> None:
        from .dynamics import GPDynamics, dynamics_config

        cfg = dynamics_config(self.options["dynamics"], self.spec.roots, self.spec.names)
        self.options["dynamics"] = cfg
        self.dynamics: ModuleMap[GPDynamics] = ModuleMap()
        if cfg is None:
            return
        # without time stamps, consecutive rows of a sequence are one unit apart
        t = self.times.detach().cpu().numpy() if self._times is not None else np.arange(self.num_frames, dtype=np.float64)
        for name in cfg["nodes"]:
            rows = self.spec[name].rows
            idx = np.arange(self.num_frames) if rows is None else np.asarray(rows)
            self.dynamics[name] = GPDynamics(name, self.nodes[name].latent_dim, t[idx], seq[idx], order=cfg["order"],
                                             weight=cfg["weight"], noise_floor=cfg["noise_floor"], dtype=dtype,
                                             device=device)

    def dynamics_posterior(self, name: str):
        """The cached :class:`~hgplvm.dynamics.DynamicsPosterior` of node ``name``'s dynamics."""
        if name not in self.dynamics:
            raise ValueError(f"node {name!r} has no dynamics; nodes with dynamics: {list(self.dynamics)}")
        v = self._version()
        cache: tuple[tuple[int, ...], dict[str, DynamicsPosterior]] | None = getattr(self, "_dyn_cache", None)
        if cache is None or cache[0] != v:
            cache = (v, {})
            self._dyn_cache = cache
        if name not in cache[1]:
            cache[1][name] = self.dynamics[name].posterior(self.nodes[name].X)
        return cache[1][name]

    def simulate(self, x0: Any, steps: int, *, root: str | None = None, dt: float | None = None,
                 sample: bool = False, samples: int = 1, seed: int | None = None) -> torch.Tensor:
        """A latent trajectory of node ``root`` generated by its learnt dynamics.

        Parameters
        ----------
        x0 : array (q,) or, second-order dynamics, (2, q)
            The starting latent (the last two latents).
        steps : int
            Steps to take.
        root : str, optional
            The node whose dynamics run (default: the only node with dynamics). A root's trajectory decodes
            with :meth:`decode`.
        dt : float, optional
            Time step (the unit of the training time stamps); default the training pairs' median step.
        sample : bool
            False: the mean path (steps + 1, q). True: ``samples`` sampled paths (samples, steps + 1, q).
        seed : int, optional
            Seed of the samples.
        """
        if not len(self.dynamics):
            raise ValueError("this model has no dynamics (train it with the option dynamics=...)")
        if root is None:
            if len(self.dynamics) > 1:
                raise ValueError(f"several nodes have dynamics {list(self.dynamics)}: name one with root=...")
            root = next(iter(self.dynamics))
        post = self.dynamics_posterior(root)
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        return self.dynamics[root].simulate(post, x0, steps, dt=dt, sample=sample, samples=samples, generator=gen)

    # ------------------------------------------------------------------ initialisation
    @torch.no_grad()
    def initialise_pca(self, seed: int = 0) -> None:
        """PCA initialisation bottom-up; kernel hyperparameters set from the targets' variance."""
        gen = torch.Generator(device="cpu").manual_seed(seed)
        init: dict[str, torch.Tensor] = {}
        for name in self.spec.bottom_up():
            node = self.nodes[name]
            T = self._targets(name, init)
            Tc = T - T.mean(0)
            q = node.latent_dim
            U, S, _ = torch.linalg.svd(Tc, full_matrices=False)
            k = min(q, S.shape[0])
            X = U[:, :k] * S[:k]
            if k < q or not S[0] > 0 or (S[:k] < 1e-9 * S[0]).any():  # S[0] = 0: targets that never move
                extra = torch.randn(X.shape[0], q, generator=gen, dtype=X.dtype).to(X.device) * 1e-2
                extra[:, :k] += X / X.std(0).clamp_min(1e-9)
                X = extra
            X = (X - X.mean(0)) / X.std(0, unbiased=False).clamp_min(1e-9)
            node.set_latents(X)
            init[name] = node.X
            # targets that never move (a constant leaf) have variance 0; an outputscale of 0 would be a raw
            # value of -inf (a model that cannot be saved), so the kernel starts at unit variance instead
            var = float(Tc.pow(2).mean())
            self._init_kernel(node, var if var > 1e-12 else 1.0)
        for name, dyn in self.dynamics.items():
            dyn.initialise(self.nodes[name].X)

    @staticmethod
    def _init_kernel(node: LatentNode, var: float) -> None:
        k = node.kernel
        kernels = k.kernels if isinstance(k, gpytorch.kernels.AdditiveKernel) else [k]
        for kk in kernels:
            if hasattr(kk, "base_kernel"):
                kk.outputscale = var
                # start at 1 (unit-variance latents), or above a floor of 1 or more: a value on the floor
                # has an infinite raw parameter and the first step is non-finite
                floor = float(getattr(kk.base_kernel.raw_lengthscale_constraint, "lower_bound", 0.0))
                kk.base_kernel.lengthscale = torch.full_like(kk.base_kernel.lengthscale, max(1.0, 1.5 * floor))
            elif isinstance(kk, gpytorch.kernels.LinearKernel):
                kk.variance = torch.full_like(kk.variance, var * 0.1)
        if node.fixed_noise is None:
            node.noise = max(0.01 * var, 2 * node.raw_noise_constraint.lower_bound.item())

    # ------------------------------------------------------------------ objective
    def log_likelihood(self) -> torch.Tensor:
        """Sum over nodes of ``log p(T_i | X_i)`` (total over frames)."""
        total = torch.zeros((), dtype=self.dtype, device=self.device)
        for name, node in self.nodes.items():
            total = total + node.log_density(self._targets(name))
        return total

    def _time_covariance(self, rows: torch.Tensor | None) -> torch.Tensor:
        t = self.times if rows is None else self.times[rows]
        s = self.sequences if rows is None else self.sequences[rows]
        ls = self.options["time_lengthscale"]
        if ls is None:
            dt = torch.diff(torch.sort(self.times).values)
            dt = dt[dt > 0]
            ls = 5.0 * float(dt.median()) if dt.numel() else 1.0
        d = (t[:, None] - t[None, :]) / ls  # scaled before squaring: stamps far apart must not overflow
        K = torch.exp(-0.5 * d * d) * (s[:, None] == s[None, :]).to(t.dtype)
        noise = self.options["time_noise"]
        return (1 - noise) * K + noise * torch.eye(t.shape[0], dtype=t.dtype, device=t.device)

    def log_prior(self) -> torch.Tensor:
        """Root priors plus kernel hyperpriors."""
        total = torch.zeros((), dtype=self.dtype, device=self.device)
        for r in self.spec.roots:
            X = self.nodes[r].X
            if self.spec.root_prior == "normal":
                total = total - 0.5 * X.pow(2).sum() - 0.5 * X.numel() * math.log(2 * math.pi)
            elif self.spec.root_prior == "gp_time":
                from .linalg import gaussian_log_density

                Kt = self._time_covariance(self.node_rows(r))
                total = total + gaussian_log_density(Kt, X, where=f"time prior of root {r!r}")
        for name, dyn in self.dynamics.items():
            total = total + dyn.log_density(self.nodes[name].X) + dyn.log_hyperprior()
        for node in self.nodes.values():
            total = total + node.log_hyperprior()
        return total

    def log_joint(self) -> torch.Tensor:
        """The training objective: log likelihood + log prior, a total over all frames (scalar)."""
        return self.log_likelihood() + self.log_prior()

    # ------------------------------------------------------------------ posterior cache
    def _version(self) -> tuple[int, ...]:
        """The parameters' version counters and identities: the key of every cache of derived quantities.
        The parameter list is read once (the tree is fixed at construction; :meth:`_apply` reads it anew):
        walking gpytorch's module tree for it took ~1 ms, a tenth of a small fit call."""
        params = self.__dict__.get("_param_list")
        if params is None:
            params = self.__dict__["_param_list"] = tuple(self.parameters())
        return tuple(p._version for p in params) + tuple(id(p) for p in params)

    def posteriors(self) -> dict[str, NodePosterior]:
        """Cholesky factors and weights of every node at the current parameters (cached, no gradients)."""
        v = self._version()
        if self._cache is None or self._cache[0] != v:
            self._cache = (v, {name: node.posterior(self._targets(name)) for name, node in self.nodes.items()})
        return self._cache[1]

    # ------------------------------------------------------------------ decoding
    def _check_latent(self, name: str, x: Any, *, keep_shape: bool = False) -> torch.Tensor:
        q = self.nodes[name].latent_dim
        t = _as_tensor(x, self.dtype, self.device, f"latent of node {name!r}") if not isinstance(x, torch.Tensor) else x
        if t.is_complex() or t.dtype == torch.bool:
            raise ValueError(f"latent of node {name!r} must be real numbers, got a {t.dtype} tensor")
        if t.dtype != self.dtype:
            t = t.to(self.dtype)
        if t.ndim == 1 and not keep_shape:
            t = t[None]
        if t.ndim == 0 or t.shape[-1] != q:
            raise ValueError(f"latent of node {name!r} must have last dimension {q}, got shape {tuple(t.shape)}")
        if t.numel() == 0:
            raise ValueError(f"latent of node {name!r} is an empty batch (shape {tuple(t.shape)}); pass at least one")
        if not torch.isfinite(t.detach()).all():
            raise ValueError(f"latent of node {name!r} contains NaN or inf")
        return t

    def _check_latents(self, latents: Mapping[str, Any], names: Any, what: str) -> dict[str, torch.Tensor]:
        """Every node in ``names`` checked by :meth:`_check_latent`, with one batch shape among them."""
        if not isinstance(latents, Mapping):
            raise ValueError(f"{what} needs a mapping node name -> latent, got {type(latents).__name__}")
        out: dict[str, torch.Tensor] = {}
        batch = None
        for name in names:
            if name not in latents:
                raise ValueError(f"{what} needs a latent for node {name!r}")
            t = self._check_latent(name, latents[name], keep_shape=True)
            if batch is None:
                batch = t.shape[:-1]
            elif t.shape[:-1] != batch:
                raise ValueError(f"{what}: latent of node {name!r} has batch shape {tuple(t.shape[:-1])}, "
                                 f"others {tuple(batch)}")
            out[name] = t
        return out

    def children_means(
        self, name: str, x: torch.Tensor, *, with_var: bool = False
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """Posterior means of the children's latents given node ``name``'s latent ``x`` (..., q)."""
        if name not in self.nodes:
            raise ValueError(f"no node named {name!r}; nodes: {list(self.nodes)}")
        if self.spec[name].is_leaf:
            raise ValueError(f"node {name!r} is a leaf: it has no children")
        x = self._check_latent(name, x, keep_shape=True)
        post = self.posteriors()[name]
        mean, var = self.nodes[name].predict(post, x, with_var=with_var)
        out: dict[str, torch.Tensor] = {}
        start = 0
        for c in self.spec[name].children:
            q = self.nodes[c].latent_dim
            out[c] = mean[..., start:start + q]
            start += q
        return out, var

    def decode_latents(self, latents: Mapping[str, torch.Tensor], *, with_var: bool = True,
                       check: bool | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Leaf outputs in Y's units from each leaf's latent: mean (..., D) and variance (..., D).

        Differentiable with respect to the latents. ``latents`` must hold every leaf, finite, with one batch
        shape (a ``ValueError`` otherwise). ``check=False`` skips those checks; ``None`` (the default) skips
        them when a latent requires grad: an optimiser's trial point, which may leave the finite numbers and
        whose non-finite result the optimiser handles (:func:`hgplvm.optim.batched_lbfgs` backs off).
        """
        means: list[torch.Tensor] = []
        vars_: list[torch.Tensor] = []
        cols: list[torch.Tensor] = []
        if _should_check(check, latents):
            latents = self._check_latents(latents, self.spec.leaves, "decode_latents")
        posts = self.posteriors()
        for leaf in self.spec.leaves:
            x = latents[leaf]
            m, v = self.nodes[leaf].predict(posts[leaf], x, with_var=with_var, include_noise=True)
            means.append(m)
            if v is not None:
                vars_.append(v[..., None].expand_as(m))
            cols.append(self.leaf_columns(leaf))
        order = torch.argsort(torch.cat(cols))
        mean = torch.cat(means, dim=-1)[..., order] * self.Y_scale + self.Y_mean
        var = None
        if with_var:
            var = torch.cat(vars_, dim=-1)[..., order] * self.Y_scale**2
        return mean, var

    def decode(self, root_latents: Any, *, root: str | None = None, with_var: bool = True) -> Decoded:
        """Decode down the tree from root latents (B, q_root) to all D columns.

        Each child's latent is its parent's posterior mean; leaf outputs are posterior means and variances
        in Y's units. Batched over B and differentiable with respect to ``root_latents`` (a tensor).
        """
        root = self.resolve_root(root)
        lat: dict[str, torch.Tensor] = {root: self._check_latent(root, root_latents)}
        for name in self.nodes_below(root):
            if not self.spec[name].is_leaf:
                ch, _ = self.children_means(name, lat[name])
                lat.update(ch)
        mean, var = self.decode_latents(lat, with_var=with_var)
        return Decoded(mean, var if var is not None else torch.zeros_like(mean), lat)

    def resolve_root(self, root: str | None) -> str:
        """``root`` checked to be a root, or the one root when None (``ValueError`` with several)."""
        roots = self.spec.roots
        if root is None:
            if len(roots) > 1:
                raise ValueError(f"this model has several roots {list(roots)}: name one with root=...")
            return roots[0]
        if root not in roots:
            raise ValueError(f"{root!r} is not a root; roots: {list(roots)}")
        return root

    def nodes_below(self, root: str) -> list[str]:
        """Nodes under ``root`` (itself included), parents before children."""
        order = [n for n in self.spec.top_down()]
        keep: set[str] = {root}
        for n in order:
            if n in keep:
                keep.update(self.spec[n].children)
        return [n for n in order if n in keep]

    def latent_log_prior(self, latents: Mapping[str, torch.Tensor], *, root: str | None = None,
                         check: bool | None = None,
                         unobserved: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The tree as a prior over one frame's latents: (...,) log density.

        ``log p(x_root) + sum_internal log N(x_children | mean(x_node), var(x_node) + noise)`` for every node
        under ``root``; differentiable in the latents. Used when projecting or fitting with all latents free.
        Every latent under ``root`` must be given and finite (``check=False`` skips that, as in
        :meth:`decode_latents`). ``unobserved``: child name -> (...,) bool, rows where that child's latent
        is left out of its parent's density (integrated out: a hidden leaf whose conditional is given
        elsewhere, :mod:`hgplvm.conditional`).
        """
        root = self.resolve_root(root)
        if _should_check(check, latents):
            latents = self._check_latents(latents, self.nodes_below(root), "latent_log_prior")
        posts = self.posteriors()
        xr = latents[root]
        if self.spec.root_prior == "none":
            total = torch.zeros(xr.shape[:-1], dtype=xr.dtype, device=xr.device)
        else:
            # the time prior's marginal at one frame is N(0, I) as well (unit prior variance)
            total = -0.5 * (xr**2).sum(-1) - 0.5 * xr.shape[-1] * math.log(2 * math.pi)
        for name in self.nodes_below(root):
            ns = self.spec[name]
            if ns.is_leaf:
                continue
            t = torch.cat([latents[c] for c in ns.children], dim=-1)
            mask = None
            if unobserved and any(c in unobserved for c in ns.children):
                mask = torch.cat([(~unobserved[c])[..., None].expand_as(latents[c]) if c in unobserved
                                  else torch.ones_like(latents[c], dtype=torch.bool) for c in ns.children], dim=-1)
            total = total + self.nodes[name].predictive_log_density(posts[name], latents[name], t, mask)
        return total

    def summary(self) -> str:
        """A printable table of nodes, sizes and hyperparameters."""
        lines = [f"HGPLVM: {self.num_frames} frames, {self.num_columns} columns, "
                 f"{len(self.nodes)} nodes, roots {list(self.spec.roots)}"]
        with torch.no_grad():
            obj = float(self.log_joint())
        lines.append(f"log joint {obj:.6g} total ({obj / self.num_frames:.4g} per frame)")
        lines.append(f"{'node':<18}{'targets':>9}{'q':>4}  {'lengthscales':<28}{'outputscale':>12}{'noise':>11}")
        for name in self.spec.top_down():
            node = self.nodes[name]
            ns = self.spec[name]
            d = len(ns.columns) if ns.is_leaf else sum(self.nodes[c].latent_dim for c in ns.children)
            ls = ", ".join(f"{v:.3g}" for v in node.lengthscale.detach().tolist())
            lines.append(f"{name:<18}{d:>9}{node.latent_dim:>4}  {ls:<28}{float(node.outputscale.detach()):>12.4g}"
                         f"{float(node.noise.detach()):>11.3g}")
        return "\n".join(lines)

    # ------------------------------------------------------------------ training / projection / io
    def iter_fit(self, **kwargs: Any):
        """Generator of :class:`~hgplvm.training.FitState`; see :func:`hgplvm.training.iter_fit`."""
        from .training import iter_fit

        return iter_fit(self, **kwargs)

    def fit(self, **kwargs: Any):
        """Train by joint MAP (drains :meth:`iter_fit`); returns the list of states."""
        from .training import fit

        return fit(self, **kwargs)

    def project(self, Y_new: Any, mask: Any = None, **kwargs: Any):
        """Latents of new frames; see :func:`hgplvm.projection.project`."""
        from .projection import project

        return project(self, Y_new, mask, **kwargs)

    def save(self, path: Any) -> None:
        """Save as one safetensors file (weights) carrying the JSON config in its header."""
        from .io import save

        save(self, path)

    @classmethod
    def load(cls, path: Any, *, device: torch.device | str | None = None, require_checksum: bool = False) -> HGPLVM:
        """Read a file written by :meth:`save`; see :func:`hgplvm.io.load` for what is checked."""
        from .io import load

        return load(path, device=device, require_checksum=require_checksum)

    def extra_config(self) -> dict[str, Any]:
        return {"has_times": self._times is not None}

