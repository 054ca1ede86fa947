"""Projection of new frames into a trained model's latent spaces.

For new rows ``y*`` (full, or partial with a mask of observed columns) every node's latent is found
*jointly* by maximising, per row::

    sum_leaves log N(y*_obs | mean_leaf(x_leaf), var_leaf(x_leaf))                (observed columns only)
  + sum_internal log N(x_children | mean_node(x_node), var_node(x_node))         (the tree as a prior)
  + log p(x_root)

with L-BFGS, batched over all rows and starts at once. The starts are the training latents of the training
frames nearest to each row on its observed columns (multi-start), and the best start per row is kept.
A leaf whose columns are all missing is pulled only by its parent, which is how the hierarchy fills in a
missing body part. ``free="root"`` instead optimises the root latent alone and decodes down the tree.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .optim import batched_lbfgs

if TYPE_CHECKING:
    from .model import HGPLVM

__all__ = ["Projection", "project", "nearest_training_frames"]


@dataclass(frozen=True)
class Projection:
    """Projected latents and the reconstruction of every column.

    Attributes
    ----------
    latents : dict str -> Tensor (B, q)
        Every node's latent (nodes under the chosen root).
    mean, var : Tensor (B, D)
        Decoded columns (Y units): observed and missing alike.
    log_prob : Tensor (B,)
        The maximised objective per row.
    root : list of str
        The root each row was projected under (several roots: the better one).
    """

    latents: dict[str, torch.Tensor]
    mean: torch.Tensor
    var: torch.Tensor
    log_prob: torch.Tensor
    root: list[str]


#: Observed values further than this many training scales from the training mean are refused: their
#: squared residuals would overflow and the objective would be -inf.
MAX_STANDARDISED = 1e150


def _prepare(model: HGPLVM, Y_new: Any, mask: Any) -> tuple[torch.Tensor, torch.Tensor]:
    from .data import as_real_tensor

    Y = as_real_tensor(Y_new, model.dtype, model.device, "Y_new")
    if Y.ndim == 1:
        Y = Y[None]
    if Y.ndim != 2 or Y.shape[1] != model.num_columns:
        raise ValueError(f"Y_new must be (B, {model.num_columns}), got shape {tuple(Y.shape)}")
    if Y.shape[0] == 0:
        raise ValueError(f"Y_new has no rows (shape {tuple(Y.shape)}); pass at least one row to project")
    if mask is None:
        m = torch.ones_like(Y, dtype=torch.bool)
    else:
        try:
            m = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask, device=model.device)
        except (TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"mask must be a boolean array: {e}") from None
        if m.dtype != torch.bool:
            raise ValueError(f"mask must be boolean (True = observed), got dtype {m.dtype}")
        if m.ndim == 1 and m.shape[0] == Y.shape[1]:
            m = m[None].expand_as(Y)
        if m.shape != Y.shape:
            raise ValueError(f"mask must be (D,) or {tuple(Y.shape)}, got {tuple(m.shape)}")
    bad = m & ~torch.isfinite(Y)
    if bad.any():
        r, c = (int(v) for v in bad.nonzero()[0])
        raise ValueError(f"Y_new has a non-finite observed value at row {r}, column {c} (mask it out)")
    if not m.any(1).all():
        r = int((~m.any(1)).nonzero()[0])
        raise ValueError(f"row {r} of Y_new has no observed column")
    Yn = torch.where(m, (Y - model.Y_mean) / model.Y_scale, torch.zeros_like(Y))
    far = m & ~(Yn.abs() <= MAX_STANDARDISED)
    if far.any():
        r, c = (int(v) for v in far.nonzero()[0])
        raise ValueError(f"Y_new[{r}, {c}] = {float(Y[r, c]):.3g} is more than {MAX_STANDARDISED:g} training scales "
                         "from the training data (wrong units?): its density underflows")
    return Yn, m


def nearest_training_frames(
    model: HGPLVM, Yn: torch.Tensor, mask: torch.Tensor, k: int, rows: torch.Tensor | None = None
) -> torch.Tensor:
    """Indices (B, k) of the training frames nearest to each standardised row on its observed columns."""
    T = model.Yn if rows is None else model.Yn[rows]
    mf = mask.to(T.dtype)
    d = (Yn**2 * mf).sum(1, keepdim=True) - 2 * (Yn * mf) @ T.T + mf @ (T**2).T
    k = min(k, T.shape[0])
    return torch.topk(d, k, dim=1, largest=False).indices


MISSING = ("marginal", "mode", "conditional", "conditional_mean")


#: ``project``'s particle conditional (chosen on held-out training clips; bench/RESULTS.md, issue #18): the
#: particles weighted by the observed columns through a k-nearest-neighbour Gaussian kernel (10 particles,
#: width half the 10th one's distance)
DEFAULT_CONDITIONAL: dict[str, Any] = {"bandwidth": 0.5, "neighbours": 10, "weights": "features", "adaptive": True}


def _resolve_missing(model: HGPLVM, missing: str | None, conditional: dict[str, Any] | None, free: str,
                     m: torch.Tensor) -> tuple[str, Any]:
    """``project``'s ``missing`` (None: its default) and the conditional it needs (or None)."""
    name = "conditional_mean" if missing is None else missing
    if not name.startswith("conditional"):
        if conditional:
            raise ValueError(f"conditional= is for missing='conditional' or 'conditional_mean', not {name!r}")
        return name, None
    usable = free == "all" and len(model.spec.roots) == 1 and len(model.spec.leaves) > 1
    if missing is None and (not usable or not bool(hidden_leaves(model, m).any())):
        return "marginal", None
    if free != "all" or len(model.spec.roots) != 1:
        raise ValueError(f"missing={name!r} needs free='all' and a model with one root")
    from .conditional import LeafConditional

    return name, LeafConditional(model, **{**DEFAULT_CONDITIONAL, **(conditional or {})})


def hidden_leaves(model: HGPLVM, m: torch.Tensor) -> torch.Tensor:
    """(B, L) bool: the leaves (``model.spec.leaves`` order) with no observed column in each row of ``m``."""
    return torch.stack([~m[:, model.leaf_columns(leaf)].any(1) for leaf in model.spec.leaves], 1)


def _objective(model: HGPLVM, root: str, lat: dict[str, torch.Tensor], Yn: torch.Tensor,
               m: torch.Tensor, free: str, missing: str = "marginal", cond: Any = None) -> torch.Tensor:
    posts = model.posteriors()
    if cond is not None:
        # a hidden leaf leaves its parent's density and enters the particle conditional instead
        hid = hidden_leaves(model, m)
        unobs = {leaf: hid[:, k] for k, leaf in enumerate(model.spec.leaves)}
        total = model.latent_log_prior(lat, root=root, check=False, unobserved=unobs)
        rows = hid.any(1).nonzero()[:, 0]
        if rows.numel():
            lp = cond.log_density({leaf: lat[leaf][rows] for leaf in model.spec.leaves}, hid[rows])
            total = total.index_add(0, rows, lp)
        missing = "marginal"
    elif free == "root":
        # children follow their parents' posterior means; only the root prior and the leaves remain
        lat = model.decode(lat[root], root=root, with_var=False).latents
        xr = lat[root]
        total = torch.zeros(xr.shape[:-1], dtype=xr.dtype, device=xr.device)
        if model.spec.root_prior != "none":
            total = total - 0.5 * (xr**2).sum(-1)
    else:
        total = model.latent_log_prior(lat, root=root, check=False)  # trial points: batched_lbfgs handles inf
    for leaf in model.spec.leaves:
        if leaf not in lat:
            continue
        cols = model.leaf_columns(leaf)
        total = total + model.node(leaf).predictive_log_density(posts[leaf], lat[leaf], Yn[:, cols], m[:, cols],
                                                                missing=missing)
    return total


def project(
    model: HGPLVM,
    Y_new: Any,
    mask: Any = None,
    *,
    root: str | None = None,
    starts: int = 4,
    max_iter: int = 100,
    free: str = "all",
    missing: str | None = None,
    conditional: dict[str, Any] | None = None,
    init: str = "nearest",
    refine: int | None = None,
    progress: bool = False,
) -> Projection:
    """Find latents for new rows of Y.

    Parameters
    ----------
    Y_new : array (B, D)
        New frames in Y's units; values at unobserved entries are ignored (may be NaN).
    mask : bool array (B, D) or (D,), optional
        True where a column is observed. None: all observed.
    root : str, optional
        Project under this root; None tries every root and keeps the better objective per row.
    starts : int
        Multi-start from the latents of this many nearest training frames (on the observed columns).
    max_iter : int
        L-BFGS iterations (each with a strong-Wolfe line search), for all rows and starts at once.
    free : {"all", "root"}
        Optimise every node's latent jointly (default), or only the root's with the children decoded.
    missing : {None, "marginal", "mode", "conditional", "conditional_mean"}
        None (default): ``"conditional_mean"`` where some row has a wholly hidden leaf and the model can
        (``free="all"``, one root, two or more leaves), else ``"marginal"`` (a flat model, or nothing
        hidden: today's projection exactly). Why: on held-out training clips the parent's mean put a
        hidden dog leg at the training mean leg, the particle conditional's mean near a k-NN regression
        of it (bench/RESULTS.md, "the particle conditional of a hidden leaf"). Unobserved columns are
        integrated out (``"marginal"``: they add nothing, so a hidden leaf's latent follows its parent's mean, which reverts into the empty centre of the leaf's latent space and decodes
        towards the mean pose), or maximised over as well (``"mode"``: each adds its log predictive variance,
        which keeps a hidden leaf where its GP has training data; see
        :meth:`hgplvm.LatentNode.predictive_log_density`). ``"conditional"`` (``free="all"``, one root): a
        leaf with no observed column leaves its parent's density and gets the particle conditional of
        :class:`hgplvm.conditional.LeafConditional` given the row's other leaves (the parent's uncertainty
        integrated over with the training frames as samples); ``"conditional_mean"``: the same projection,
        then each hidden leaf's columns are the conditional's predictive mean (and variance) of its decoded
        training features, and its latent is refitted to that mean
        (:meth:`~hgplvm.conditional.LeafConditional.predictive_features`, ``mean_latents``); with
        ``weights="features"`` the particles are weighted by the observed columns themselves.
    conditional : dict, optional
        Keywords of :class:`~hgplvm.conditional.LeafConditional` (``bandwidth``, ``hidden_bandwidth``,
        ``neighbours``, ``weights``, ``adaptive``) for the two conditional choices, over
        :data:`DEFAULT_CONDITIONAL`.
    init : {"nearest", "encoder"}
        Start from the latents of the nearest training frames (multi-start, default) or from the model's
        encoder (:mod:`hgplvm.encoder`, one start; the model must have a ``"targets"`` encoder).
    refine : int, optional
        With ``init="encoder"``: L-BFGS iterations from the encoder's latents (default ``max_iter``); 0
        returns the encoder's latents themselves, decoded.
    """
    if missing is not None and missing not in MISSING:
        raise ValueError(f"missing must be one of {MISSING}, got {missing!r}")
    if init not in ("nearest", "encoder"):
        raise ValueError(f"init must be 'nearest' or 'encoder', got {init!r}")
    if refine is not None and (init != "encoder" or refine < 0):
        raise ValueError(f"refine (got {refine}) needs init='encoder' and must be >= 0")
    encoder = None
    if init == "encoder":
        from .encoder import TARGETS, get_encoder

        encoder = get_encoder(model, TARGETS)
        if encoder is None:
            raise ValueError("init='encoder' needs a model with an encoder: train one with "
                             "hgplvm.encoder.train_target_encoder(model)")
        max_iter = max_iter if refine is None else refine
    if free not in ("all", "root"):
        raise ValueError(f"free must be 'all' or 'root', got {free!r}")
    for name, v, low in (("starts", starts, 1), ("max_iter", max_iter, 0)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
    Yn, m = _prepare(model, Y_new, mask)
    missing, cond = _resolve_missing(model, missing, conditional, free, m)
    roots = [model.resolve_root(root)] if root is not None or len(model.spec.roots) == 1 else list(model.spec.roots)
    best: Projection | None = None
    for r in tqdm(roots, desc="project", disable=not progress or len(roots) == 1, leave=False):
        res = _project_under(model, r, Yn, m, starts, max_iter, free, missing, encoder, cond)
        if best is None:
            best = res
            continue
        better = res.log_prob > best.log_prob
        lat = {k: torch.where(better[:, None], res.latents[k], best.latents[k])
               for k in res.latents if k in best.latents}
        best = Projection(
            lat,
            torch.where(better[:, None], res.mean, best.mean),
            torch.where(better[:, None], res.var, best.var),
            torch.where(better, res.log_prob, best.log_prob),
            [r if b else o for b, o in zip(better.tolist(), best.root, strict=True)],
        )
    assert best is not None
    return best


def _project_under(model: HGPLVM, root: str, Yn: torch.Tensor, m: torch.Tensor, starts: int,
                   max_iter: int, free: str, missing: str = "marginal", encoder: Any = None,
                   cond: Any = None) -> Projection:
    B = Yn.shape[0]
    names = model.nodes_below(root)
    init: dict[str, torch.Tensor] = {}
    if encoder is not None:
        S = 1
        with torch.no_grad():
            out = encoder(Yn, m)
        init = {name: out[name].to(model.dtype) for name in names}
    else:
        rows = model.node_rows(root)
        idx = nearest_training_frames(model, Yn, m, starts, rows)  # (B, S) local to the root's rows
        S = idx.shape[1]
        global_idx = idx if rows is None else rows[idx]
        for name in names:
            X = model.node(name).X.detach()
            sel = idx if name == root else global_idx
            init[name] = X[sel.reshape(-1)].clone()
    free_names = [root] if free == "root" else names

    dims = [init[k].shape[1] for k in free_names]

    def optimise(init: dict[str, torch.Tensor], Yr: torch.Tensor, mr: torch.Tensor, iters: int) -> dict[str, torch.Tensor]:
        # every row is its own problem: a per-row L-BFGS, one batched evaluation per line-search trial
        def fun(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            parts = dict(zip(free_names, torch.split(x, dims, dim=1), strict=True))
            lat = {k: parts[k] if k in parts else init[k][rows] for k in names}
            return -_objective(model, root, lat, Yr[rows], mr[rows], free, missing, cond)

        if iters <= 0:
            return {k: v.detach() for k, v in init.items()}
        x0 = torch.cat([init[k] for k in free_names], dim=1)
        x, _, _ = batched_lbfgs(fun, x0, max_iter=iters, history=10, tol=1e-10)
        parts = dict(zip(free_names, torch.split(x, dims, dim=1), strict=True))
        return {k: parts[k].detach() if k in parts else init[k].detach() for k in names}

    def score(lat: dict[str, torch.Tensor], Yr: torch.Tensor, mr: torch.Tensor) -> torch.Tensor:
        lp = _objective(model, root, lat, Yr, mr, free, missing, cond)
        return torch.where(torch.isfinite(lp), lp, torch.full_like(lp, -torch.inf))

    # phase 1: every start for a few iterations; phase 2: the best start per row to the end
    first = max_iter if S == 1 else min(max_iter, max(5, max_iter // 5))
    lat = optimise(init, Yn.repeat_interleave(S, 0), m.repeat_interleave(S, 0), first)
    with torch.no_grad():
        lp = score(lat, Yn.repeat_interleave(S, 0), m.repeat_interleave(S, 0)).reshape(B, S)
        sel = torch.arange(B, device=Yn.device) * S + lp.argmax(1)
        lat = {k: v[sel] for k, v in lat.items()}
    if max_iter > first:
        lat = optimise(lat, Yn, m, max_iter - first)
    if missing == "conditional_mean":
        lat = _conditional_mean(model, cond, lat, m, Yn)
    with torch.no_grad():
        if free == "root":
            lat = model.decode(lat[root], root=root, with_var=False).latents
        best_lp = score(lat, Yn, m)
        mean, var = model.decode_latents(lat)
    assert var is not None
    if missing == "conditional_mean":
        # a hidden leaf's columns: the mixture's predictive mean and variance (its latent decodes close to it)
        obs = (Yn, m) if cond.weights == "features" else None
        pred = cond.predictive_features({leaf: lat[leaf] for leaf in model.spec.leaves}, hidden_leaves(model, m), obs)
        mean, var = mean.clone(), var.clone()
        for leaf, (rows, mu, v) in pred.items():
            cols = model.leaf_columns(leaf)
            sc = model.Y_scale[cols]
            mean[rows[:, None], cols[None]] = (mu * sc + model.Y_mean[cols]).to(mean.dtype)
            var[rows[:, None], cols[None]] = (v * sc**2).to(var.dtype)
    return Projection(lat, mean, var, best_lp, [root] * B)


def _conditional_mean(model: HGPLVM, cond: Any, lat: dict[str, torch.Tensor], m: torch.Tensor,
                      Yn: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``lat`` with every hidden leaf's latent refitted to the conditional's mean of its decoded training
    features (:meth:`hgplvm.conditional.LeafConditional.mean_latents`); with ``weights="features"`` and the
    standardised data ``Yn``, the particles are weighted by the observed columns themselves."""
    hid = hidden_leaves(model, m)
    leaves = list(model.spec.leaves)
    obs = (Yn, m) if Yn is not None and cond.weights == "features" else None
    new = cond.mean_latents({leaf: lat[leaf] for leaf in leaves}, hid, observed=obs)
    return {**lat, **new}
