"""Motion priors as decoders for fitting: latent variables of one frame -> feature row, and their prior.

The fitting code (:mod:`estimators.fitting`) sees every prior through one small interface,
:class:`Decoder`: named latent groups with their dimensions, ``features(z)`` (differentiable, batched),
``neg_log_prior(z)``, the latents of training frames (the multi-start pool) and the features they decode
to. Implementations:

- :class:`TreeDecoder` for an :class:`hgplvm.HGPLVM` (any tree, a flat GPLVM is a one-node tree), with
  ``free="root"`` (the root latent is optimised, every other node follows its parent's posterior mean) or
  ``free="all"`` (every node's latent is optimised; the tree's predictive densities are the prior);
- :class:`LinearDecoder` for the PCA prior (:class:`estimators.baselines.PCAPrior`);
- :class:`PoolDecoder`: no latent at all, the pose is the start's training pose (nearest neighbour).

Speed (see ``bench/bench_fitting.py``). A node's posterior mean at ``B`` points costs ``O(B n (q + d))``
for ``n`` training frames; its predictive variance ``O(B n^2)``. :class:`GPMean` evaluates the mean of an
RBF node with two matrix products and one ``exp`` (no gpytorch dispatch in the hot loop; checked against
:meth:`hgplvm.LatentNode.predict` in the tests), other kernels fall back to ``node.predict``. The tree
prior of ``free="all"`` uses each internal node's predictive variance *held fixed* at a reference point
(:meth:`TreeDecoder.set_reference`, called by the fitting code at the start of a stage), so the hot loop
never computes an ``O(n^2)`` variance.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch

from hgplvm import HGPLVM
from hgplvm.conditional import LeafConditional
from hgplvm.projection import MISSING

from ._cache import cache_of

if TYPE_CHECKING:
    from .baselines import PCAPrior, PoseLibrary


__all__ = ["Decoder", "GPMean", "TreeDecoder", "LinearDecoder", "PoolDecoder", "make_decoder"]


#: ``log2(e)``: the kernel's exponent is scaled by it once, so that ``exp(E) = exp2(E log2 e)`` (torch's CPU
#: ``exp2`` is faster than its ``exp``, bench/RESULTS.md; the result agrees to float rounding)
LOG2E = 1.0 / math.log(2.0)


class _RBFMeanFn(torch.autograd.Function):
    """``exp(xs Xs^T - |Xs|^2/2 - |xs|^2/2) @ A`` with a fused backward (gradient for ``xs`` only).

    The exponent is one product of augmented matrices, ``[xs, -|xs|^2/2, 1] @ [Xs^T; 1; -|Xs|^2/2]``, so
    the kernel block ``K`` (rows, n) costs one ``mm`` and an in-place ``exp2`` (the right factor comes
    pre-multiplied by ``log2 e``: ``Xa2T``); then ``K @ A`` (n, d). Backward: ``G = (dM A^T) * K``,
    ``d[xs, s, 1] = G [Xs, 1, -|Xs|^2/2]`` (the unscaled ``XaT``: ``d exp2(E log2 e) / dE = K``) and
    ``d xs = d_xs - xs * d_s``. Rows go in blocks so that a block of ``K`` stays in cache between its uses.
    """

    #: rows per block
    block = 128

    @staticmethod
    def forward(ctx, xs, XaT, Xa2T, A):  # type: ignore[override]
        xa = torch.cat([xs, -0.5 * (xs * xs).sum(-1, keepdim=True), torch.ones_like(xs[:, :1])], dim=1)
        out = xs.new_empty(xs.shape[0], A.shape[1])
        Ks = []
        for i in range(0, xs.shape[0], _RBFMeanFn.block):
            K = torch.mm(xa[i:i + _RBFMeanFn.block], Xa2T).exp2_()
            torch.mm(K, A, out=out[i:i + _RBFMeanFn.block])
            Ks.append(K)
        ctx.save_for_backward(xs, XaT, A, *Ks)
        return out

    @staticmethod
    def backward(ctx, dM):  # type: ignore[override]
        xs, XaT, A, *Ks = ctx.saved_tensors
        q = xs.shape[1]
        dxa = xs.new_empty(xs.shape[0], q + 2)
        At, Xa = A.T, XaT.T
        for k, K in enumerate(Ks):
            sl = slice(k * _RBFMeanFn.block, k * _RBFMeanFn.block + K.shape[0])
            G = torch.mm(dM[sl], At).mul_(K)
            torch.mm(G, Xa, out=dxa[sl])
        dxs = dxa[:, :q] - xs * dxa[:, q:q + 1]
        return dxs, None, None, None


class GPMean:
    """Posterior mean of one trained node at new latent points, fast for RBF kernels.

    Parameters
    ----------
    model, name
        The H-GPLVM and the node.
    dtype
        Computation dtype (float64 default; float32 halves the time with errors ~1e-6 of the signal).
    posteriors
        ``model.posteriors()`` when the caller has it already (building many means at once).
    """

    def __init__(self, model: HGPLVM, name: str, dtype: torch.dtype = torch.float64,
                 posteriors: Mapping[str, Any] | None = None) -> None:
        node = model.node(name)
        post = (model.posteriors() if posteriors is None else posteriors)[name]
        self.node, self.post, self.dtype = node, post, dtype
        self.fast = node.kernel_name == "rbf"
        if self.fast:
            with torch.no_grad():
                ls = node.lengthscale.detach().reshape(-1)
                self.inv_ls = (1.0 / ls).to(dtype)
                Xs = (post.X / ls).to(dtype)
                half_sq = 0.5 * (Xs**2).sum(-1)
                # augmented (q + 2, n): [Xs^T; 1; -|Xs|^2 / 2]
                self.XaT = torch.cat([Xs.T, torch.ones_like(half_sq)[None], -half_sq[None]]).contiguous()
                self.Xa2T = (self.XaT * LOG2E).contiguous()
                self.A = (post.alpha * node.outputscale.detach()).to(dtype)  # (n, d)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Mean ``(..., d)`` at ``x`` ``(..., q)``, in the dtype of ``x``; differentiable in ``x``."""
        if not self.fast:
            m, _ = self.node.predict(self.post, x.to(self.post.X.dtype), with_var=False)
            return m.to(x.dtype)
        batch = x.shape[:-1]
        xs = x.reshape(-1, x.shape[-1]).to(self.dtype) * self.inv_ls
        m = _RBFMeanFn.apply(xs, self.XaT, self.Xa2T, self.A)
        return m.reshape(*batch, -1).to(x.dtype)

    def variance(self, x: torch.Tensor) -> torch.Tensor:
        """Predictive variance ``(...,)`` including the node's noise (``O(n^2)`` per point; no gradient)."""
        with torch.no_grad():
            _, v = self.node.predict(self.post, x.detach().to(self.post.X.dtype), with_var=True, include_noise=True)
        assert v is not None
        return v.to(x.dtype)


def _model_cache(model: HGPLVM) -> dict[Any, Any]:
    """What every decoder of ``model`` builds from its parameters (the GP means per dtype, the training latents,
    the nodes' noise), kept beside the model (:func:`estimators._cache.cache_of`) for its parameter state: each
    fit builds its decoders anew, a clip's fit ~10 ms, this a fifth of it (bench/RESULTS.md, session 12)."""
    cache = cache_of(model, "gp_means")
    version = model._version()
    if cache.get("version") != version:
        cache.clear()
        cache["version"] = version
        cache["latents"] = model.latents
        cache["noise"] = {n: float(node.noise.detach()) for n, node in model.nodes.items()}
    return cache


def _tree_layout(model: HGPLVM, static: dict[Any, Any]) -> dict[str, Any]:
    """What a :class:`TreeDecoder` reads off the tree and its layout (node order, latent dimensions, the leaves'
    column order, each column's leaf noise), once per model and parameter state (``static``:
    :func:`_model_cache`): building it took ~0.7 ms of each fit call (bench/RESULTS.md, session 14)."""
    if "layout" not in static:
        spec = model.spec
        order = list(spec.top_down())
        cols = {leaf: model.leaf_columns(leaf) for leaf in spec.leaves}
        noise = torch.empty(model.num_columns, dtype=torch.float64)
        for leaf in spec.leaves:
            noise[cols[leaf]] = static["noise"][leaf]
        # leaves whose columns are contiguous blocks (the dog layout's) concatenate in column order: no gather
        by_first = sorted(spec.leaves, key=lambda leaf: int(cols[leaf][0]) if cols[leaf].numel() else -1)
        blocks = torch.cat([cols[leaf] for leaf in by_first])
        static["layout"] = {
            "order": order, "internal": [n for n in order if not spec[n].is_leaf],
            "latent_dims": {n: model.node(n).latent_dim for n in order}, "column_noise": noise,
            "perm": torch.argsort(torch.cat([cols[leaf] for leaf in spec.leaves])),
            "leaf_order": by_first if torch.equal(blocks, torch.arange(blocks.numel())) else None,
        }
    return static["layout"]


def _gp_means(model: HGPLVM, dtype: torch.dtype, cache: dict[Any, Any] | None = None) -> dict[str, GPMean]:
    """Every node's :class:`GPMean` in ``dtype``, built once per model and parameter state (:func:`_model_cache`)."""
    cache = _model_cache(model) if cache is None else cache
    if dtype not in cache:
        posts = model.posteriors()  # once: its cache check walks every parameter
        cache[dtype] = {n: GPMean(model, n, dtype, posts) for n in model.spec.top_down()}
    return dict(cache[dtype])


class Decoder:
    """Interface of a motion prior for fitting (see the module docstring)."""

    #: latent group name -> dimension, in packing order
    dims: dict[str, int]
    num_columns: int

    def features(self, z: Mapping[str, torch.Tensor]) -> torch.Tensor:  # (B, D)
        raise NotImplementedError

    def neg_log_prior(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor | None = None,
                      ) -> torch.Tensor:  # (B,)
        """``-log p(z)`` (B,); ``hidden`` (B, L) bool: the rows' leaves (:meth:`leaf_columns` order) that no
        point of positive weight depends on (used by a tree with ``missing="mode"``; others ignore it)."""
        raise NotImplementedError

    def leaf_columns(self) -> list[torch.Tensor] | None:
        """Feature columns of each leaf whose hidden-ness :meth:`neg_log_prior` uses, or None (default)."""
        return None

    def reseat_hidden(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> dict[str, torch.Tensor]:
        """Latents ``z`` with the hidden leaves (``hidden`` (B, L), :meth:`leaf_columns` order) moved to a
        start of their own (default: unchanged)."""
        return dict(z)

    def fill_hidden(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> dict[str, torch.Tensor]:
        """Latents ``z`` with the hidden leaves set by the prior after the fit (default: unchanged)."""
        return dict(z)

    def pool_latents(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Latents ``{group: (M, q)}`` of training frames ``idx`` (M,)."""
        raise NotImplementedError

    def pool_features(self) -> torch.Tensor:
        """``(N, D)`` features decoded at the training latents (what a start decodes to)."""
        raise NotImplementedError

    def set_reference(self, z: Mapping[str, torch.Tensor], pool_index: torch.Tensor | None = None) -> None:
        """Fix anything held constant during a stage at the latents ``z`` (default: nothing); ``pool_index``
        says that ``z`` are the training latents of those training frames."""

    def take_reference(self, idx: torch.Tensor) -> None:
        """Keep the reference of rows ``idx`` only (after selecting starts)."""

    def all_latents(self, z: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every latent group the prior has, given the optimised ones ``z`` (default: ``z`` itself)."""
        return dict(z)

    def start_from(self, z: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A start for this decoder from another stage's :meth:`all_latents` (default: ``z`` itself)."""
        return dict(z)

    def subset(self, idx: torch.Tensor) -> Decoder:
        """A view whose per-row state (references) holds rows ``idx`` (for batched line searches)."""
        return self

    def latent_scales(self) -> dict[str, torch.Tensor]:
        """Natural scale of each latent dimension (the optimiser works in these units); default 1."""
        return {}

    @property
    def num_latent(self) -> int:
        return sum(self.dims.values())


def _unscale(prior: HGPLVM | PCAPrior | PoseLibrary, Yn: torch.Tensor) -> torch.Tensor:
    return Yn * prior.Y_scale.to(Yn.dtype) + prior.Y_mean.to(Yn.dtype)


class TreeDecoder(Decoder):
    """An H-GPLVM as a decoder (see the module docstring).

    Parameters
    ----------
    model
        A trained :class:`hgplvm.HGPLVM` with one root.
    free
        ``"root"`` or ``"all"``.
    dtype
        Dtype of the GP products (float64 default).
    prior_variance
        ``"reference"`` (default): each internal node's predictive variance at the reference latents,
        held fixed; ``"noise"``: the node's noise variance only (the variance at a training latent).
    variance_floor
        Added to every internal node's predictive variance in the tree prior: a looser tree lets the
        visible leaves deviate from their parent's prediction without dragging the parent (and with it
        the prediction of occluded leaves) away from plausible configurations.
    residual
        With ``free="all"`` and ``residual > 0``: the feature row is ``mean(x_leaf) + e`` with a free
        residual ``e`` (latent group ``"residual"``, ``D`` values) and the prior
        ``e_d ~ N(0, residual^2 * noise_leaf(d))`` (standardised units): the leaf GP's own likelihood
        ``y ~ N(mean, noise)`` instead of its mean alone, so a pose can leave the mean manifold by what the
        model calls noise (0: the mean, as in the classic decoding).
    missing
        ``"marginal"`` (default): a leaf that no weighted point depends on (``hidden`` in
        :meth:`neg_log_prior`) is pulled by its parent's term alone. ``"mode"`` (with ``free="all"``): such a
        leaf also adds ``d_leaf / 2 * log v_leaf(x_leaf)``, its GP's predictive variance with noise at its
        latent: the exact maximum over its unobserved feature values of ``log N(y | mean(x), v(x))``
        (constant ``log 2 pi`` dropped), so that the fit is joint MAP over latents and the hidden leaf's
        columns, as ``HGPLVM.project(..., missing="mode")``. It keeps a hidden leaf's latent where its GP is
        confident (near its training latents) instead of wherever its parent's mean points. Visible
        leaves are unchanged (their columns are pinned by the data; their residual prior keeps the fixed
        noise). Costs ``O(n^2)`` per hidden leaf and row per evaluation. ``"conditional"``: such a leaf
        leaves its parent's term and gets the particle conditional of
        :class:`hgplvm.conditional.LeafConditional` given the row's other leaves (``conditional``: its
        keywords), and :meth:`reseat_hidden` moves it to the particle of largest weight;
        ``"conditional_mean"``: the same, and after the fit (:meth:`fill_hidden`) its latent is refitted
        to the conditional's mean of its decoded training features. ``O(N sum q)`` per row.
    """

    def __init__(self, model: HGPLVM, free: str = "all", *, dtype: torch.dtype = torch.float64,
                 prior_variance: str = "reference", variance_floor: float = 0.0, residual: float = 0.0,
                 missing: str = "marginal", conditional: Mapping[str, Any] | None = None) -> None:
        if free not in ("root", "all"):
            raise ValueError(f"free must be 'root' or 'all', got {free!r}")
        if missing not in MISSING:
            raise ValueError(f"missing must be one of {MISSING}, got {missing!r}")
        self.missing = missing
        self.conditional: LeafConditional | None = None
        if missing.startswith("conditional") and free == "all" and len(model.spec.leaves) > 1:
            self.conditional = LeafConditional(model, **dict(conditional or {}))
        if prior_variance not in ("reference", "noise"):
            raise ValueError(f"prior_variance must be 'reference' or 'noise', got {prior_variance!r}")
        if len(model.spec.roots) != 1:
            raise ValueError(f"fitting needs a model with one root, this one has {list(model.spec.roots)}")
        self.model, self.free, self.prior_variance = model, free, prior_variance
        self.variance_floor = float(variance_floor)
        self.root = model.spec.roots[0]
        static = _model_cache(model)
        self._static = static  # this parameter state's: what every decoder of the model derives alike
        lay = _tree_layout(model, static)
        self.order, self.internal = lay["order"], lay["internal"]
        self.means = _gp_means(model, dtype, static)
        names = [self.root] if free == "root" else self.order
        self.dims = {n: lay["latent_dims"][n] for n in names}
        self.num_columns = model.num_columns
        self.residual = float(residual) if free == "all" else 0.0
        if self.residual > 0:
            self.dims["residual"] = self.num_columns
            self._res_var = lay["column_noise"] * self.residual**2
        self._perm, self._leaf_order = lay["perm"], lay["leaf_order"]
        self._scale = model.Y_scale.detach()
        self._mean = model.Y_mean.detach()
        self._train = dict(static["latents"])
        self._noise = {n: static["noise"][n] for n in self.internal}
        self._var: dict[str, torch.Tensor] | None = None  # per internal node (B,)
        self._pool: torch.Tensor | None = None

    def _children(self, name: str, x: torch.Tensor) -> dict[str, torch.Tensor]:
        m = self.means[name](x)
        out, start = {}, 0
        for c in self.model.spec[name].children:
            q = self.model.node(c).latent_dim
            out[c] = m[..., start:start + q]
            start += q
        return out

    def start_from(self, z: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``z`` plus a zero feature residual when this decoder has one and ``z`` (another stage's latents,
        e.g. the root-only coarse stage's) does not."""
        out = dict(z)
        if self.residual > 0 and "residual" not in out:
            rows = next(iter(out.values())).shape[0]
            out["residual"] = torch.zeros(rows, self.num_columns, dtype=self._res_var.dtype)
        return out

    def all_latents(self, z: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every node's latent: the free ones from ``z``, the others as their parents' means."""
        if self.free == "all":
            return dict(z)
        lat = {self.root: z[self.root]}
        for n in self.internal:
            lat.update(self._children(n, lat[n]))
        return lat

    def features(self, z: Mapping[str, torch.Tensor]) -> torch.Tensor:
        lat = self.all_latents(z)
        if self._leaf_order is not None:
            Yn = torch.cat([self.means[leaf](lat[leaf]) for leaf in self._leaf_order], dim=-1)
        else:
            Yn = torch.cat([self.means[leaf](lat[leaf]) for leaf in self.model.spec.leaves], dim=-1)[..., self._perm]
        if self.residual > 0:
            Yn = Yn + z["residual"]
        return Yn * self._scale.to(Yn.dtype) + self._mean.to(Yn.dtype)

    def leaf_columns(self) -> list[torch.Tensor] | None:
        if self.free != "all" or self.missing == "marginal" or (self.missing != "mode" and self.conditional is None):
            return None
        return [self.model.leaf_columns(leaf) for leaf in self.model.spec.leaves]

    def _leaf_index(self) -> dict[str, int]:
        return {leaf: k for k, leaf in enumerate(self.model.spec.leaves)}

    def _conditional_rows(self, hidden: torch.Tensor) -> torch.Tensor:
        """Rows with a hidden leaf and a visible one (a row with every leaf hidden keeps the tree prior)."""
        return (hidden.any(1) & ~hidden.all(1)).nonzero()[:, 0]

    def reseat_hidden(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> dict[str, torch.Tensor]:
        out = dict(z)
        cond = self.conditional
        if cond is None:
            return out
        rows = self._conditional_rows(hidden)
        if rows.numel() == 0:
            return out
        h = hidden[rows]
        best = cond.best_particle({leaf: z[leaf][rows] for leaf in cond.leaves}, h)
        for k, leaf in enumerate(cond.leaves):
            r = rows[h[:, k]]
            if r.numel():
                new = out[leaf].clone()
                new[r] = cond.particles[leaf][best[h[:, k]]].to(new.dtype)
                out[leaf] = new
        return out

    def fill_hidden(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> dict[str, torch.Tensor]:
        out = dict(z)
        cond = self.conditional
        if cond is None or self.missing != "conditional_mean":
            return out
        rows = self._conditional_rows(hidden)
        if rows.numel() == 0:
            return out
        new = cond.mean_latents({leaf: z[leaf][rows] for leaf in cond.leaves}, hidden[rows])
        for leaf in cond.leaves:
            v = out[leaf].clone()
            v[rows] = new[leaf].to(v.dtype)
            out[leaf] = v
        return out

    def neg_log_prior(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor | None = None) -> torch.Tensor:
        xr = z[self.root]
        if self.model.spec.root_prior == "none":
            total = torch.zeros(xr.shape[:-1], dtype=xr.dtype, device=xr.device)
        else:
            total = 0.5 * (xr * xr).sum(-1)
        if self.free == "root":
            return total
        if self.residual > 0:
            r = z["residual"]
            total = total + 0.5 * (r * r / self._res_var.to(r.dtype)).sum(-1)
        cond = self.conditional if hidden is not None else None
        keep: dict[str, torch.Tensor] = {}
        rows = None
        if cond is not None:
            assert hidden is not None
            if hidden.shape != (xr.shape[0], len(cond.leaves)):
                raise ValueError(f"hidden must have shape ({xr.shape[0]}, {len(cond.leaves)}), "
                                 f"got {tuple(hidden.shape)}")
            rows = self._conditional_rows(hidden)
            if rows.numel():
                for c, k in self._leaf_index().items():
                    keep[c] = ~(hidden[:, k] & ~hidden.all(1))  # a row with every leaf hidden keeps the tree
        for n in self.internal:
            ch = self._children(n, z[n])
            r2 = sum(((z[c] - m) ** 2).sum(-1) * (keep[c].to(m.dtype) if c in keep else 1.0)
                     for c, m in ch.items())
            total = total + 0.5 * r2 / self._variance(n, z[n])
        if self.missing == "mode" and hidden is not None:
            total = total + self._hidden_log_variance(z, hidden)
        if cond is not None and hidden is not None and rows is not None and rows.numel():
            lp = cond.log_density({leaf: z[leaf][rows] for leaf in cond.leaves}, hidden[rows])
            total = total.index_add(0, rows, -lp.to(total.dtype))
        return total

    def _hidden_log_variance(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> torch.Tensor:
        """``sum over hidden leaves of d_leaf / 2 * log v_leaf(x_leaf)`` (B,), differentiable in the latents."""
        leaves = self.model.spec.leaves
        xr = z[self.root]
        if hidden.shape != (xr.shape[0], len(leaves)):
            raise ValueError(f"hidden must have shape ({xr.shape[0]}, {len(leaves)}), got {tuple(hidden.shape)}")
        out = torch.zeros(xr.shape[0], dtype=xr.dtype, device=xr.device)
        for k, leaf in enumerate(leaves):
            rows = hidden[:, k].nonzero()[:, 0]
            if rows.numel() == 0:
                continue
            mean = self.means[leaf]
            x = z[leaf][rows]
            _, v = mean.node.predict(mean.post, x.to(mean.post.X.dtype), include_noise=True)
            assert v is not None
            d = float(mean.post.alpha.shape[1])
            out = out.index_add(0, rows, (0.5 * d * torch.log(v)).to(out.dtype))
        return out

    def _variance(self, name: str, x: torch.Tensor) -> torch.Tensor:
        if self.prior_variance == "noise" or self._var is None:
            return torch.full(x.shape[:-1], self._noise[name] + 1e-6 + self.variance_floor, dtype=x.dtype,
                              device=x.device)
        v = self._var[name]
        if v.shape != x.shape[:-1]:
            raise RuntimeError(f"reference variance of node {name!r} has shape {tuple(v.shape)}, latents "
                               f"{tuple(x.shape)}; call set_reference with these rows")
        return v.to(x.dtype) + self.variance_floor

    def set_reference(self, z: Mapping[str, torch.Tensor], pool_index: torch.Tensor | None = None) -> None:
        if self.free == "root" or self.prior_variance == "noise":
            self._var = None
            return
        if isinstance(pool_index, Mapping):  # a training frame per node (see nearest_training)
            train = self.training_variances()
            self._var = {n: train[n][pool_index[n]].to(z[n].dtype) for n in self.internal}
            return
        if pool_index is not None:
            train = self.training_variances()
            self._var = {n: train[n][pool_index].to(z[n].dtype) for n in self.internal}
            return
        self._var = {n: self.means[n].variance(z[n]) for n in self.internal}

    def training_variances(self) -> dict[str, torch.Tensor]:
        """Every internal node's predictive variance (with noise) at its own training latents (n,), computed
        once per model and parameter state (``O(n^3)``: the inverse of the node's Cholesky factor) and kept in the
        model's cache (:func:`_model_cache`)."""
        cache = self._static.setdefault("training_variances", {})
        for n in self.internal:
            if n not in cache:
                gp = self.means[n]  # the closed form at the training latents (LatentNode.training_variance)
                cache[n] = gp.node.training_variance(gp.post).to(self._train[n].dtype)
        return {n: cache[n] for n in self.internal}

    def nearest_training(self, z: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per internal node, the training frame (B,) whose latent is nearest to ``z[node]`` in units of
        the node's lengthscales: a reference for latents that are not a training frame's (an encoder's),
        at ``O(n q)`` a point instead of the predictive variance's ``O(n^2)``."""
        out = {}
        for n in self.internal:
            key = ("nearest", n, z[n].dtype)
            if key not in self._static:  # the scaled training latents and their squared norms, once
                ls = self.model.node(n).lengthscale.detach().to(z[n].dtype)
                X = self._train[n].to(z[n].dtype) / ls
                self._static[key] = (1.0 / ls, torch.cat([-2 * X.T, (X * X).sum(-1)[None]]).contiguous())
            inv_ls, A = self._static[key]
            x = z[n].detach() * inv_ls
            # |X_j|^2 - 2 x . X_j by one product of [x, 1]; min's first index (argmin's, at 0.6x its time)
            out[n] = (torch.cat([x, torch.ones_like(x[:, :1])], 1) @ A).min(1).indices
        return out

    def take_reference(self, idx: torch.Tensor) -> None:
        if self._var is not None:
            self._var = {k: v[idx] for k, v in self._var.items()}

    def subset(self, idx: torch.Tensor) -> TreeDecoder:
        if self._var is None:
            return self
        view = object.__new__(TreeDecoder)
        view.__dict__.update(self.__dict__)
        view._var = {k: v[idx] for k, v in self._var.items()}
        return view

    def pool_latents(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {n: self._train[n][idx].clone() for n in self.dims if n != "residual"}
        if self.residual > 0:
            out["residual"] = torch.zeros(idx.shape[0], self.num_columns, dtype=self._res_var.dtype)
        return out

    def latent_scales(self) -> dict[str, torch.Tensor]:
        """Each node's lengthscales, capped at 1 (a unit-variance latent); the residual's prior std."""
        if "latent_scales" not in self._static:
            self._static["latent_scales"] = {n: self.model.node(n).lengthscale.detach().clamp(max=1.0)
                                             for n in self.model.nodes}
        out = {n: self._static["latent_scales"][n] for n in self.dims if n != "residual"}
        if self.residual > 0:
            out["residual"] = self._res_var.sqrt()
        return out

    def pool_features(self) -> torch.Tensor:
        if self._pool is None:
            with torch.no_grad():
                z = {n: self._train[n] for n in self.dims if n != "residual"}
                if self.residual > 0:
                    z["residual"] = torch.zeros(self._train[self.root].shape[0], self.num_columns,
                                                dtype=self._res_var.dtype)
                self._pool = torch.cat([self.features({k: v[i:i + 2048] for k, v in z.items()})
                                        for i in range(0, self._train[self.root].shape[0], 2048)])
        return self._pool


class LinearDecoder(Decoder):
    """A linear subspace (probabilistic PCA): ``features = mean + (c * sqrt(var)) @ components``, c ~ N(0, I).

    Parameters
    ----------
    prior
        An :class:`estimators.baselines.PCAPrior`.
    """

    def __init__(self, prior: Any) -> None:
        self.prior = prior
        self.dims = {"pca": int(prior.num_components)}
        self.num_columns = int(prior.num_columns)
        self._basis = (prior.components * prior.variances.sqrt()[:, None]).detach()  # (k, D) standardised
        self._pool: torch.Tensor | None = None

    def features(self, z: Mapping[str, torch.Tensor]) -> torch.Tensor:
        c = z["pca"]
        return _unscale(self.prior, c @ self._basis.to(c.dtype))

    def neg_log_prior(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor | None = None) -> torch.Tensor:
        c = z["pca"]
        return 0.5 * (c * c).sum(-1)

    def pool_latents(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"pca": self.prior.coefficients[idx].clone()}

    def pool_features(self) -> torch.Tensor:
        if self._pool is None:
            self._pool = self.features({"pca": self.prior.coefficients})
        return self._pool


class PoolDecoder(Decoder):
    """No latent: the pose is the start's own training pose (the nearest-neighbour baseline).

    ``features`` needs the pool index of every row: :meth:`set_rows`.
    """

    def __init__(self, prior: Any) -> None:
        self.prior = prior
        self.dims = {}
        self.num_columns = int(prior.num_columns)
        self._pool = _unscale(prior, prior.Yn).detach()
        self._rows: torch.Tensor | None = None

    def set_rows(self, idx: torch.Tensor) -> None:
        self._rows = idx

    def features(self, z: Mapping[str, torch.Tensor]) -> torch.Tensor:
        if self._rows is None:
            raise RuntimeError("PoolDecoder.features needs set_rows first")
        return self._pool[self._rows]

    def neg_log_prior(self, z: Mapping[str, torch.Tensor], hidden: torch.Tensor | None = None) -> torch.Tensor:
        assert self._rows is not None
        return torch.zeros(self._rows.shape[0], dtype=self._pool.dtype)

    def subset(self, idx: torch.Tensor) -> PoolDecoder:
        view = object.__new__(PoolDecoder)
        view.__dict__.update(self.__dict__)
        view._rows = None if self._rows is None else self._rows[idx]
        return view

    def pool_latents(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {}

    def pool_features(self) -> torch.Tensor:
        return self._pool


def make_decoder(prior: Any, free: str, **options: Any) -> Decoder:
    """The decoder of a prior: ``free`` is ``"root"`` / ``"all"`` (H-GPLVM), ``"latent"`` (any latent
    prior: "all" for trees, the coefficients for PCA) or ``"none"`` (the nearest training pose)."""
    if free == "none":
        return PoolDecoder(prior)
    if isinstance(prior, HGPLVM):
        return TreeDecoder(prior, "all" if free == "latent" else free, **options)
    from .baselines import PCAPrior

    if isinstance(prior, PCAPrior):  # its coefficients are its only ("root") latent
        return LinearDecoder(prior)
    raise ValueError(f"cannot fit with a prior of type {type(prior).__name__}")

