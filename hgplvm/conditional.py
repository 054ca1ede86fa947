"""The conditional of unseen leaves given the seen ones, as a kernel mixture over the training frames.

Why. In the tree prior a leaf whose data are all missing is pulled only by its parent's GP mean. Away from
the parent's own training latents that mean reverts towards the centre of the leaf's latent space, and a
leaf's (standardised) training latents lie on a shell around an empty centre: the hidden leaf lands where
its GP decodes the training mean pose. The parent's predictive *mean* ignores how uncertain the parent's
latent is given the visible leaves.

What. The training frames serve as particles of the joint distribution of every leaf's latent: frame ``n``
has the training latents ``X_i[n]`` of every leaf ``i``. Given the latents ``x_i`` of the visible leaves ``V``
of a row, the hidden leaves ``H`` get the mixture::

    p(x_H | x_V) = sum_n w_n prod_{h in H} N(x_h | X_h[n], tau_h^2 I)
    w_n          = prod_{i in V} N(x_i | X_i[n], s_i^2 I) / sum_m (same for m)

the parent's uncertainty integrated out with the training frames as samples of the joint (a
Nadaraya-Watson / kernel-density conditional). It is differentiable in every latent, costs
``O(N sum_i q_i)`` per row, and its modes sit at training latents of the hidden leaf, never in the hole.
The bandwidths are per leaf: ``s_i = bandwidth * h_i``, ``tau_h = hidden_bandwidth * h_h``, with ``h_i``
the median distance of a training latent of leaf ``i`` to its nearest other one (the latents' own spacing).

:class:`LeafConditional` gives the log density (as a prior term), the weights, the best particle (a start)
and expectations under the weights (e.g. of the hidden leaf's decoded features, the mixture's mean), and
:meth:`LeafConditional.mean_latents` a hidden leaf's latent refitted to the mixture's mean features. Used by
:func:`hgplvm.projection.project` with ``missing="conditional"`` / ``"conditional_mean"`` and by the
fitting code of :mod:`estimators`.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import torch

from .optim import batched_lbfgs

if TYPE_CHECKING:
    from .model import HGPLVM

__all__ = ["LeafConditional", "latent_spacing"]

_CACHE: weakref.WeakKeyDictionary[Any, dict[Any, Any]] = weakref.WeakKeyDictionary()


def cached(model: HGPLVM, key: Any, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
    """``compute()`` kept beside ``model`` (weakly) until one of its parameters changes."""
    version = tuple(int(p._version) for p in model.parameters())
    store = _CACHE.setdefault(model, {})
    hit = store.get(key)
    if hit is None or hit[0] != version:
        hit = (version, compute())
        store[key] = hit
    return hit[1]


def latent_spacing(X: torch.Tensor, max_rows: int = 2000) -> float:
    """Median distance of a row of ``X`` (N, q) to its nearest *distinct* row (on at most ``max_rows`` rows,
    evenly spaced; repeated rows, e.g. a held pose, do not make it 0); 0 for fewer than two distinct rows."""
    if X.shape[0] < 2:
        return 0.0
    step = max(1, X.shape[0] // max_rows)
    Xs = X[::step]
    d2 = (Xs * Xs).sum(1)[:, None] - 2 * Xs @ X.T + (X * X).sum(1)[None]
    idx = torch.arange(Xs.shape[0]) * step
    d2[torch.arange(Xs.shape[0]), idx] = torch.inf
    scale = float((X * X).sum(1).max()) + 1e-300
    d2 = torch.where(d2 <= 1e-24 * scale, torch.full_like(d2, torch.inf), d2)
    nn = d2.min(1).values
    nn = nn[torch.isfinite(nn)]
    return float(nn.sqrt().median()) if nn.numel() else 0.0


class LeafConditional:
    """The particle conditional of hidden leaves of a trained :class:`~hgplvm.HGPLVM` (module docstring).

    Parameters
    ----------
    model
        A trained model whose leaves all have one latent per training frame (no node ``rows``).
    bandwidth
        ``s_i / h_i`` for the visible leaves' kernels (> 0).
    hidden_bandwidth
        ``tau_h / h_h`` for the hidden leaves' kernels (> 0; default ``bandwidth``).
    neighbours
        Only the ``neighbours`` particles of largest weight per row enter (their indices are chosen
        without gradient); None: all ``N``.
    weights
        ``"latents"``: the weights compare the visible leaves' latents with the particles' (kernel width
        ``s_i = bandwidth * h_i`` per leaf); ``"features"``: they compare what the visible leaves decode
        to (each leaf's GP mean at ``x_i``) with what the particles decode to (the GP mean at the training
        latents), standardised columns, one width ``s = bandwidth * h_F`` for all leaves, ``h_F`` the median
        nearest-neighbour distance of the particles' decoded rows (a kernel regression on the pose itself,
        where every column counts once; a leaf's latent distances need not follow its pose distances).
    adaptive
        With ``neighbours`` K: each row's widths are scaled by its distance to its K-th nearest particle
        (in units of the widths above; without gradient), so that about K particles carry the weight
        wherever the row lies (a k-nearest-neighbour kernel), and ``bandwidth`` is relative to that.

    Attributes
    ----------
    leaves : list of str
        The model's leaves: the order of the ``hidden`` masks' columns.
    particles : dict str -> Tensor (N, q)
        Each leaf's training latents.
    spacing : dict str -> float
        ``h_i`` of each leaf.
    """

    def __init__(self, model: HGPLVM, *, bandwidth: float = 2.0, hidden_bandwidth: float | None = None,
                 neighbours: int | None = None, weights: str = "latents", adaptive: bool = False) -> None:
        if adaptive and neighbours is None:
            raise ValueError("adaptive=True needs neighbours (the K-th nearest particle sets each row's width)")
        self.adaptive = bool(adaptive)
        if weights not in ("latents", "features"):
            raise ValueError(f"weights must be 'latents' or 'features', got {weights!r}")
        self.weights = weights
        hb = bandwidth if hidden_bandwidth is None else hidden_bandwidth
        for name, v in (("bandwidth", bandwidth), ("hidden_bandwidth", hb)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if neighbours is not None and (isinstance(neighbours, bool) or not isinstance(neighbours, int)
                                       or neighbours < 1):
            raise ValueError(f"neighbours must be a positive integer or None, got {neighbours!r}")
        self.model = model
        self.leaves = list(model.spec.leaves)
        if len(self.leaves) < 2:
            raise ValueError(f"the conditional of a hidden leaf needs a model with at least two leaves; this one "
                             f"has {self.leaves} (a flat model has nothing to condition on)")
        with_rows = [leaf for leaf in self.leaves if model.node_rows(leaf) is not None]
        if with_rows:
            raise ValueError(f"leaves {with_rows} have latents for a subset of the training frames only (node "
                             "rows): the conditional needs every leaf's training latent of every frame")
        self.particles = {leaf: model.node(leaf).X.detach() for leaf in self.leaves}
        N = next(iter(self.particles.values())).shape[0]
        if N < 1:
            raise ValueError("the model has no training latents (0 frames)")
        self.num_particles = N
        self.spacing = {leaf: max(latent_spacing(X), 1e-6) for leaf, X in self.particles.items()}
        self.bandwidth, self.hidden_bandwidth = float(bandwidth), float(hb)
        self.neighbours = neighbours
        self._s2 = {leaf: (self.bandwidth * h) ** 2 for leaf, h in self.spacing.items()}
        self._t2 = {leaf: (self.hidden_bandwidth * h) ** 2 for leaf, h in self.spacing.items()}
        self._norms = {leaf: (X * X).sum(1) for leaf, X in self.particles.items()}
        if weights == "features":
            F = {leaf: self.training_means(leaf) for leaf in self.leaves}
            hF = max(latent_spacing(torch.cat([F[leaf] for leaf in self.leaves], 1)), 1e-6)
            self._coords = F
            self._coord_norms = {leaf: (f * f).sum(1) for leaf, f in F.items()}
            self._s2 = {leaf: (self.bandwidth * hF) ** 2 for leaf in self.leaves}
            self.feature_spacing = hF

    def training_means(self, leaf: str) -> torch.Tensor:
        """(N, d_leaf) the leaf GP's mean at its own training latents (standardised columns: what a particle
        decodes to), kept beside the model until its parameters change."""
        model = self.model

        def compute() -> torch.Tensor:
            node, post = model.node(leaf), model.posteriors()[leaf]
            X = self.particles[leaf]  # the training latents (a sparse node's posterior holds its inducing inputs)
            with torch.no_grad():
                return torch.cat([node.predict(post, X[i:i + 1024], with_var=False)[0]
                                  for i in range(0, X.shape[0], 1024)])

        return cached(model, ("training_means", leaf), compute)

    # ------------------------------------------------------------------ checks
    def _check(self, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> tuple[int, torch.Tensor]:
        hidden = torch.as_tensor(hidden)
        if hidden.dtype != torch.bool or hidden.ndim != 2 or hidden.shape[1] != len(self.leaves):
            raise ValueError(f"hidden must be a (B, {len(self.leaves)}) boolean mask over the leaves {self.leaves}, "
                             f"got {hidden.dtype} of shape {tuple(hidden.shape)}")
        B = hidden.shape[0]
        for leaf in self.leaves:
            x = latents.get(leaf)
            q = self.particles[leaf].shape[1]
            if x is None:
                raise ValueError(f"latents lack the leaf {leaf!r}")
            if x.shape != (B, q):
                raise ValueError(f"latent of leaf {leaf!r} must be ({B}, {q}), got {tuple(x.shape)}")
        allh = hidden.all(1)
        if allh.any():
            r = int(allh.nonzero()[0])
            raise ValueError(f"row {r} has every leaf hidden: nothing to condition on")
        return B, hidden

    def _sq(self, leaf: str, x: torch.Tensor) -> torch.Tensor:
        """``|x - X_leaf[n]|^2`` (B, N)."""
        X = self.particles[leaf].to(x.dtype)
        return ((x * x).sum(1, keepdim=True) - 2 * x @ X.T + self._norms[leaf].to(x.dtype)[None]).clamp_min(0)

    def _visible_sq(self, leaf: str, x: torch.Tensor) -> torch.Tensor:
        """The weights' squared distance (B, N) of a visible leaf's latent ``x`` to the particles."""
        if self.weights == "latents":
            return self._sq(leaf, x)
        node, post = self.model.node(leaf), self.model.posteriors()[leaf]
        f, _ = node.predict(post, x.to(post.X.dtype), with_var=False)
        f = f.to(x.dtype)
        F = self._coords[leaf].to(x.dtype)
        return ((f * f).sum(1, keepdim=True) - 2 * f @ F.T + self._coord_norms[leaf].to(x.dtype)[None]).clamp_min(0)

    # ------------------------------------------------------------------ weights
    def log_weights(self, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor,
                    observed: tuple[torch.Tensor, torch.Tensor] | None = None,
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Normalised log weights of the particles and their indices.

        Parameters
        ----------
        latents
            Leaf name -> (B, q) latents (hidden leaves' values are not used here).
        hidden
            (B, L) bool, True where a leaf (:attr:`leaves` order) is hidden in a row.
        observed
            ``(Yn, mask)`` (B, D) each: observed standardised data (the model's ``Yn`` units) and where it is
            observed. With ``weights="features"`` the visible leaves are then compared through the data
            themselves instead of their decoded latents: ``w_n`` is a kernel of the observed columns'
            distance to what particle ``n`` decodes to (the particles weighted by the data, as an
            importance sampler of the training frames would); ``latents`` are then not used here.

        Returns
        -------
        logw : (B, K)
            ``log w_n`` over the particles kept (K = N, or ``neighbours``).
        index : (B, K) int64 or None
            The particles kept (None: all, in order).
        """
        B, hidden = self._check(latents, hidden)
        x0 = latents[self.leaves[0]]
        ll = torch.zeros(B, self.num_particles, dtype=x0.dtype, device=x0.device)
        if observed is not None:
            if self.weights != "features":
                raise ValueError("observed data weigh the particles only with weights='features'")
            Yn, mask = observed
            if Yn.shape != (B, self.model.num_columns) or mask.shape != Yn.shape:
                raise ValueError(f"observed must be two ({B}, {self.model.num_columns}) arrays, got "
                                 f"{tuple(Yn.shape)} and {tuple(mask.shape)}")
            for k, leaf in enumerate(self.leaves):
                cols = self.model.leaf_columns(leaf)
                mf = (mask[:, cols] & ~hidden[:, k:k + 1]).to(ll.dtype)
                y = Yn[:, cols].to(ll.dtype) * mf
                F = self._coords[leaf].to(ll.dtype)
                d2 = ((y * y).sum(1, keepdim=True) - 2 * y @ F.T + mf @ (F * F).T).clamp_min(0)
                ll = ll - d2 / (2 * self._s2[leaf])
        else:
            for k, leaf in enumerate(self.leaves):
                vis = ~hidden[:, k]
                if not vis.any():
                    continue
                ll = ll - vis.to(ll.dtype)[:, None] * self._visible_sq(leaf, latents[leaf]) / (2 * self._s2[leaf])
        index = None
        if self.neighbours is not None and self.neighbours < self.num_particles:
            top = torch.topk(ll.detach(), self.neighbours, dim=1)
            index = top.indices
            ll = ll.gather(1, index)
            if self.adaptive:  # ll = -D^2 / (2 s^2) becomes -D^2 / (2 bandwidth^2 D_K^2)
                ll = ll / (-top.values[:, -1:]).clamp_min(1e-12) / (2 * self.bandwidth**2)
        return torch.log_softmax(ll, dim=1), index

    def best_particle(self, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> torch.Tensor:
        """(B,) the training frame of largest weight (a start for the hidden leaves)."""
        with torch.no_grad():
            logw, index = self.log_weights(latents, hidden)
            best = logw.argmax(1)
            return best if index is None else index.gather(1, best[:, None])[:, 0]

    def expectation(self, values: torch.Tensor, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor,
                    observed: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``sum_n w_n values[n]`` (B, d) for per-particle ``values`` (N, d), e.g. a hidden leaf's decoded
        training features (:meth:`training_means`): the mixture's predictive mean of them. ``observed``: see
        :meth:`log_weights`."""
        if values.ndim != 2 or values.shape[0] != self.num_particles:
            raise ValueError(f"values must be ({self.num_particles}, d), got {tuple(values.shape)}")
        logw, index = self.log_weights(latents, hidden, observed)
        w = logw.exp().to(values.dtype)
        if index is None:
            return w @ values
        return (w[..., None] * values[index]).sum(1)

    # ------------------------------------------------------------------ density
    def log_density(self, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor) -> torch.Tensor:
        """``log p(x_H | x_V)`` (B,) of each row's hidden leaves given its visible ones (0 where no leaf is
        hidden); differentiable in every latent."""
        logw, index = self.log_weights(latents, hidden)
        B = logw.shape[0]
        comp = torch.zeros_like(logw)
        any_hidden = hidden.any(1)
        for k, leaf in enumerate(self.leaves):
            h = hidden[:, k]
            if not h.any():
                continue
            x = latents[leaf]
            q = x.shape[1]
            d2 = self._sq(leaf, x)
            if index is not None:
                d2 = d2.gather(1, index)
            t2 = self._t2[leaf]
            lg = -d2 / (2 * t2) - 0.5 * q * math.log(2 * math.pi * t2)
            comp = comp + h.to(lg.dtype)[:, None] * lg
        out = torch.logsumexp(logw + comp, dim=1)
        return torch.where(any_hidden, out, torch.zeros(B, dtype=out.dtype, device=out.device))

    # ------------------------------------------------------------------ a leaf's latent for features
    def predictive_features(self, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor,
                            observed: tuple[torch.Tensor, torch.Tensor] | None = None,
                            ) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The mixture's predictive mean and variance of each hidden leaf's columns (standardised units).

        Returns leaf -> ``(rows (R,), mean (R, d), var (R, d))`` for the rows where the leaf is hidden:
        ``mean = sum_n w_n f(X[n])``, ``var = sum_n w_n (f(X[n]) - mean)^2 + noise_leaf`` (per column),
        with ``f`` the leaf's GP mean at its training latents (:meth:`training_means`).
        """
        B, hidden = self._check(latents, hidden)
        with torch.no_grad():
            logw, index = self.log_weights(latents, hidden, observed)
            w = logw.exp()
        out = {}
        for k, leaf in enumerate(self.leaves):
            rows = hidden[:, k].nonzero()[:, 0]
            if rows.numel() == 0:
                continue
            F = self.training_means(leaf).to(w.dtype)
            wr = w[rows]
            Fi = F[None].expand(rows.numel(), -1, -1) if index is None else F[index[rows]]
            mean = (wr[..., None] * Fi).sum(1)
            var = (wr[..., None] * (Fi - mean[:, None]) ** 2).sum(1) + float(self.model.node(leaf).noise.detach())
            out[leaf] = (rows, mean, var)
        return out

    def mean_latents(self, latents: Mapping[str, torch.Tensor], hidden: torch.Tensor, *, max_iter: int = 30,
                     observed: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """``latents`` with each hidden leaf's latent refitted to the conditional's mean of its decoded
        training features (the particles' GP means, weighted by :meth:`log_weights`).

        Per hidden leaf and row: ``t = sum_n w_n f_h(X_h[n])`` and the latent minimises
        ``|f_h(x) - t|^2 / (2 s^2) + |x - xbar|^2 / (2 S^2)`` by L-BFGS from the particle of largest
        weight, where ``xbar`` and ``S^2`` (per dimension, plus ``h_h^2``) are the weighted mean and variance
        of the particles' latents and ``s^2`` the weighted mean squared distance of their features to ``t``
        (per column): a Gaussian summary of the mixture keeps ``x`` among the weighted particles (the leaf's
        GP mean reverts to the training mean away from them, where a plain least-squares fit can run).
        Rows without a hidden leaf are unchanged. ``observed``: see :meth:`log_weights`.
        """
        B, hidden = self._check(latents, hidden)
        out = {k: v for k, v in latents.items()}
        rows = (hidden.any(1)).nonzero()[:, 0]
        if rows.numel() == 0:
            return out
        h = hidden[rows]
        with torch.no_grad():
            lat = {leaf: latents[leaf][rows].detach().to(torch.float64) for leaf in self.leaves}
            obs = None if observed is None else (observed[0][rows], observed[1][rows])
            logw, index = self.log_weights(lat, h, obs)
            w = logw.exp()
            best = logw.argmax(1)
        for k, leaf in enumerate(self.leaves):
            sel = h[:, k]
            if not sel.any():
                continue
            F, X = self.training_means(leaf).to(w.dtype), self.particles[leaf].to(w.dtype)
            ws = w[sel]
            if index is None:
                Fi, Xi = F[None].expand(ws.shape[0], -1, -1), X[None].expand(ws.shape[0], -1, -1)
                x0 = X[best[sel]]
            else:
                Fi, Xi = F[index[sel]], X[index[sel]]
                x0 = X[index[sel].gather(1, best[sel][:, None])[:, 0]]
            t = (ws[..., None] * Fi).sum(1)
            s2 = ((ws[..., None] * (Fi - t[:, None]) ** 2).sum(1).mean(1) + 1e-8)[:, None]
            xbar = (ws[..., None] * Xi).sum(1)
            S2 = (ws[..., None] * (Xi - xbar[:, None]) ** 2).sum(1) + self.spacing[leaf] ** 2
            x = self._fit_leaf(leaf, t, s2, xbar, S2, x0, max_iter)
            new = out[leaf].detach().clone()
            new[rows[sel]] = x.to(new.dtype)
            out[leaf] = new
        return out

    def _fit_leaf(self, leaf: str, t: torch.Tensor, s2: torch.Tensor, xbar: torch.Tensor, S2: torch.Tensor,
                  x0: torch.Tensor, max_iter: int) -> torch.Tensor:
        node = self.model.node(leaf)
        post = self.model.posteriors()[leaf]

        def fun(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            m, _ = node.predict(post, x, with_var=False)
            return (0.5 * ((m - t[rows]) ** 2).sum(-1) / s2[rows, 0]
                    + 0.5 * ((x - xbar[rows]) ** 2 / S2[rows]).sum(-1))

        x, _, _ = batched_lbfgs(fun, x0.to(post.X.dtype).detach().clone(), max_iter=max_iter, history=10, tol=1e-10)
        return x.detach()
