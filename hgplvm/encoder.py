"""Amortised inference: a small torch MLP from (masked) observations to the latents of every node.

Projection (:mod:`hgplvm.projection`) finds a new frame's latents by optimisation from the latents of the
nearest training frames. An encoder learns that map once, after the GP is trained: from a row of
observations (values plus a mask of which are observed) straight to every node's latent, so that a new
frame costs one forward pass. It serves as the start of the optimisation (``init="encoder"``) or, with no
refinement, as the answer.

:class:`LatentEncoder` is the network (inputs standardised, the values of unobserved inputs replaced by
0 and the mask appended as 0/1 indicators; outputs standardised per latent dimension).
:func:`train_encoder` fits one by mini-batch Adam on samples from a callable; :func:`train_target_encoder`
is the model's own encoder: its inputs are the model's standardised data columns, and it is trained on the
training frames with random masks of whole leaves (the tree's parts), to the training latents.

Encoders are kept beside the model by name (:func:`attach_encoder`, :func:`get_encoder`; ``"targets"`` is
the model's own), outside its ``state_dict``, so training and the posterior caches never see them. They are
saved in the model file: tensors under ``encoder.<name>.``, their config as JSON under the header key
:data:`HEADER_KEY` (:mod:`hgplvm.io`).
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm.auto import tqdm

if TYPE_CHECKING:
    from .model import HGPLVM

__all__ = [
    "LatentEncoder", "train_encoder", "latent_loss", "train_target_encoder", "attach_encoder", "get_encoder",
    "detach_encoder", "encoder_names", "HEADER_KEY", "TARGETS",
]

#: Header key of the encoders' configs in a model file.
HEADER_KEY = "hgplvm.encoders"
#: Name of a model's own encoder (inputs: its standardised data columns).
TARGETS = "targets"
_VERSION = 1
#: model -> {name: encoder}, beside the model (weak keys), never inside it
_ENCODERS: weakref.WeakKeyDictionary[Any, dict[str, LatentEncoder]] = weakref.WeakKeyDictionary()


class LatentEncoder(torch.nn.Module):
    """MLP ``(values (B, F), mask (B, F)) -> {node: latent (B, q)}``.

    Parameters
    ----------
    num_inputs : int
        F, the input values per row.
    outputs : sequence of (name, q)
        The latent groups it predicts, in order.
    hidden : sequence of int
        Widths of the hidden layers (SiLU between layers).
    kind : str
        What the inputs are (``"targets"``: the model's standardised columns; others are the caller's,
        e.g. canonicalised 3D joints), checked by users of the encoder.
    extra : dict
        JSON-able data its user needs beside the weights (saved in the file's header; keep it small).
    heads : int
        K >= 1 hypotheses per row (a multi-hypothesis head: K sets of latents, trained with a min-over-K
        loss; :meth:`forward_heads`). :meth:`forward` and :meth:`forward_flat` give the first head.
    """

    # buffers, registered in __init__: the input and output standardisation
    in_mean: torch.Tensor
    in_scale: torch.Tensor
    out_mean: torch.Tensor
    out_scale: torch.Tensor

    def __init__(self, num_inputs: int, outputs: Sequence[tuple[str, int]], hidden: Sequence[int] = (256, 256),
                 *, kind: str = TARGETS, extra: Mapping[str, Any] | None = None, heads: int = 1) -> None:
        super().__init__()
        if num_inputs < 1 or not outputs:
            raise ValueError(f"an encoder needs inputs and outputs, got {num_inputs} inputs, outputs {list(outputs)}")
        if int(heads) < 1:
            raise ValueError(f"an encoder needs heads >= 1, got {heads}")
        self.heads = int(heads)
        self.num_inputs = int(num_inputs)
        self.outputs = [(str(n), int(q)) for n, q in outputs]
        self.hidden = [int(h) for h in hidden]
        self.kind = str(kind)
        self.extra = dict(extra or {})
        nout = sum(q for _, q in self.outputs)
        layers: list[torch.nn.Module] = []
        width = 2 * self.num_inputs
        for h in self.hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.SiLU()]
            width = h
        layers.append(torch.nn.Linear(width, self.heads * nout))
        self.net = torch.nn.Sequential(*layers)
        self.register_buffer("in_mean", torch.zeros(self.num_inputs))
        self.register_buffer("in_scale", torch.ones(self.num_inputs))
        self.register_buffer("out_mean", torch.zeros(nout))
        self.register_buffer("out_scale", torch.ones(nout))

    @property
    def num_outputs(self) -> int:
        return sum(q for _, q in self.outputs)

    def config(self) -> dict[str, Any]:
        """JSON-able description (everything but the tensors)."""
        cfg = {"version": _VERSION, "num_inputs": self.num_inputs, "outputs": [list(o) for o in self.outputs],
               "hidden": self.hidden, "kind": self.kind, "extra": self.extra}
        if self.heads > 1:  # files of one head stay as they were
            cfg["heads"] = self.heads
        return cfg

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> LatentEncoder:
        if cfg.get("version") != _VERSION:
            raise ValueError(f"encoder config version {cfg.get('version')!r}; this library reads {_VERSION}")
        return cls(int(cfg["num_inputs"]), [(str(n), int(q)) for n, q in cfg["outputs"]],
                   [int(h) for h in cfg["hidden"]], kind=str(cfg["kind"]), extra=dict(cfg.get("extra", {})),
                   heads=int(cfg.get("heads", 1)))

    def _check(self, x: torch.Tensor, mask: torch.Tensor) -> None:
        if x.ndim != 2 or x.shape[1] != self.num_inputs:
            raise ValueError(f"encoder input must be (B, {self.num_inputs}), got shape {tuple(x.shape)}")
        if mask.shape != x.shape or mask.dtype != torch.bool:
            raise ValueError(f"encoder mask must be boolean of shape {tuple(x.shape)}, got {mask.dtype} "
                             f"{tuple(mask.shape)}")

    def forward_heads(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Every head's latents concatenated ``(B, K, sum q)``; unobserved values are ignored (may be NaN)."""
        self._check(x, mask)
        p = self.in_mean
        xs = torch.where(mask, (x.to(p.dtype) - p) / self.in_scale, torch.zeros((), dtype=p.dtype))
        out = self.net(torch.cat([xs, mask.to(p.dtype)], dim=1)).reshape(x.shape[0], self.heads, -1)
        return out * self.out_scale + self.out_mean

    def forward_flat(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The first head's latents concatenated ``(B, sum q)``; unobserved values are ignored (may be NaN)."""
        return self.forward_heads(x, mask)[:, 0]

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:  # type: ignore[override]
        """Latents ``{name: (B, q)}`` of rows ``x`` (B, F) with ``mask`` (B, F) bool (True = observed)."""
        flat = self.forward_flat(x, mask)
        return dict(zip([n for n, _ in self.outputs], torch.split(flat, [q for _, q in self.outputs], dim=1),
                        strict=True))

    @torch.no_grad()
    def set_normalisation(self, x: torch.Tensor, mask: torch.Tensor, z: torch.Tensor) -> None:
        """Input and output standardisation from samples (observed inputs only)."""
        m = mask.to(x.dtype)
        cnt = m.sum(0).clamp_min(1.0)
        mu = (torch.nan_to_num(x) * m).sum(0) / cnt
        var = ((torch.nan_to_num(x) - mu) ** 2 * m).sum(0) / cnt
        self.in_mean.copy_(mu.to(self.in_mean.dtype))
        self.in_scale.copy_(var.sqrt().clamp_min(1e-6).to(self.in_scale.dtype))
        self.out_mean.copy_(z.mean(0).to(self.out_mean.dtype))
        self.out_scale.copy_(z.std(0).clamp_min(1e-6).to(self.out_scale.dtype))


#: sampler(generator, batch size) -> (values (B, F), mask (B, F) bool, targets (B, ...): by default the
#: target latents (B, sum q); with a ``loss`` hook whatever the hook compares with)
Sampler = Callable[[np.random.Generator, int], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
#: loss(encoder, values (B, F), mask (B, F), targets (B, ...)) -> scalar training loss
Loss = Callable[["LatentEncoder", torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def latent_loss(weights: torch.Tensor | None = None) -> Loss:
    """The default loss of :func:`train_encoder`: weighted squared latent error ``sum_k w_k (z_k - zhat_k)^2``
    averaged over rows; with several heads the smallest over the heads (min-over-K: each row trains the
    head nearest to its target)."""

    def loss(encoder: LatentEncoder, x: torch.Tensor, m: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        pred = encoder.forward_heads(x, m)
        err = pred - z.to(pred.dtype)[:, None]
        w = torch.ones(pred.shape[-1], dtype=pred.dtype) if weights is None else weights.reshape(-1).to(pred.dtype)
        if w.shape[0] != pred.shape[-1]:
            raise ValueError(f"latent_loss: {w.shape[0]} weights for an encoder of {pred.shape[-1]} latents")
        return (err * err * w).sum(-1).min(1).values.mean()

    return loss


def train_encoder(
    encoder: LatentEncoder,
    sample: Sampler,
    *,
    steps: int = 3000,
    batch: int = 256,
    lr: float = 3e-3,
    weight_decay: float = 0.0,
    loss: Loss | None = None,
    normalise: bool = True,
    seed: int | np.random.Generator = 0,
    progress: bool = False,
    desc: str = "encoder",
    validate: tuple[Callable[[LatentEncoder], float], int] | None = None,
) -> dict[str, Any]:
    """Fit ``encoder`` by Adam on fresh samples each step (cosine-decayed learning rate, loss smoothed by an
    exponential moving average for the record).

    The loss is ``loss(encoder, x, mask, targets)`` of a sampled batch; default :func:`latent_loss` with unit
    weights (``latent_loss(latent_loss_weights(model, names))`` weighs an error by how much it moves the
    decoded output). With ``normalise`` the input and output standardisation comes from a first batch of
    4096 samples (the sampler's targets must then be latents); ``normalise=False`` keeps the encoder's (a
    second stage). ``seed``: an int (a generator seeded by it draws the batches, and it seeds torch) or a
    generator to draw from (a second stage continuing the first's stream). ``validate``: ``(function,
    every)``, ``function(encoder)`` recorded every ``every`` steps. Returns a record: ``seconds``, ``steps``,
    the final training loss and, with ``validate``, its history.
    """
    if steps < 1 or batch < 1:
        raise ValueError(f"steps and batch must be >= 1, got {steps}, {batch}")
    if isinstance(seed, np.random.Generator):
        rng = seed
        torch.manual_seed(int(rng.integers(2**31)))
    else:
        rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
    t0 = time.perf_counter()
    if normalise:
        x, m, z = sample(rng, max(batch, 4096))
        if z.ndim != 2 or z.shape[1] != encoder.num_outputs:
            raise ValueError(f"normalise=True needs target latents (B, {encoder.num_outputs}), the sampler gave "
                             f"{tuple(z.shape)}")
        encoder.set_normalisation(x, m, z)
    if loss is None:
        loss = latent_loss()
    check, every = validate if validate is not None else (None, 0)
    if validate is not None and (not callable(check) or int(every) < 1):
        raise ValueError(f"validate must be (function, every >= 1), got {validate!r}")
    opt = torch.optim.AdamW(encoder.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    history: list[tuple[int, float]] = []
    ema = None
    encoder.train()
    for step in tqdm(range(steps), desc=desc, disable=not progress, leave=False):
        x, m, z = sample(rng, batch)
        value = loss(encoder, x, m, z)
        if value.ndim != 0:
            raise ValueError(f"the encoder's loss must be a scalar, got shape {tuple(value.shape)}")
        opt.zero_grad(set_to_none=True)
        value.backward()
        opt.step()
        sched.step()
        lv = float(value.detach())
        ema = lv if ema is None else 0.98 * ema + 0.02 * lv
        if check is not None and (step + 1) % every == 0:
            encoder.eval()
            history.append((step + 1, float(check(encoder))))
            encoder.train()
    encoder.eval()
    if not all(torch.isfinite(p).all() for p in encoder.parameters()):
        raise RuntimeError("encoder training diverged (non-finite weights); lower lr")
    return {"seconds": time.perf_counter() - t0, "steps": steps, "batch": batch, "lr": lr, "loss": ema,
            "validation": history}


# ---------------------------------------------------------------------------------------------- on the model
def attach_encoder(model: HGPLVM, encoder: LatentEncoder, name: str = TARGETS) -> None:
    """Keep ``encoder`` on ``model`` under ``name`` (saved with it; not part of its ``state_dict``)."""
    known = {n: model.nodes[n].latent_dim for n in model.nodes} if hasattr(model, "nodes") else {}
    for n, q in encoder.outputs:
        if n in known and known[n] != q:
            raise ValueError(f"encoder {name!r} predicts {q} dimensions for node {n!r}, the model has {known[n]}")
    if name == TARGETS:
        missing = sorted(set(known) - {n for n, _ in encoder.outputs})
        if missing or encoder.num_inputs != model.num_columns or encoder.kind != TARGETS:
            raise ValueError(f"the {TARGETS!r} encoder must read the model's {model.num_columns} columns and "
                             f"predict every node (missing {missing})")
    if not name or "." in name:
        raise ValueError(f"encoder name must be non-empty without dots, got {name!r}")
    _ENCODERS.setdefault(model, {})[name] = encoder.to(device=model.device)


def get_encoder(model: HGPLVM, name: str = TARGETS) -> LatentEncoder | None:
    """The encoder named ``name`` on ``model``, or None."""
    return _ENCODERS.get(model, {}).get(name)


def detach_encoder(model: HGPLVM, name: str) -> LatentEncoder | None:
    """Remove the encoder named ``name`` from ``model`` (e.g. a member of an ensemble whose first member was
    replaced); returns it, or None when there was none."""
    return _ENCODERS.get(model, {}).pop(name, None)


def encoder_names(model: HGPLVM) -> list[str]:
    return sorted(_ENCODERS.get(model, {}))


def encoder_tensors(model: HGPLVM) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """What :mod:`hgplvm.io` writes: tensors ``encoder.<name>.<key>`` and configs ``{name: config}``."""
    tensors: dict[str, torch.Tensor] = {}
    configs: dict[str, Any] = {}
    for name, enc in _ENCODERS.get(model, {}).items():
        configs[name] = enc.config()
        for k, v in enc.state_dict().items():
            tensors[f"encoder.{name}.{k}"] = v.detach().contiguous().cpu()
    return tensors, configs


def restore_encoders(model: HGPLVM, configs: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]) -> None:
    """Inverse of :func:`encoder_tensors`; ValueError naming the encoder on any mismatch."""
    if not isinstance(configs, Mapping):
        raise ValueError("encoder header is not a JSON object")
    names = {k.split(".")[1] for k in tensors}
    if names - set(configs):
        raise ValueError(f"encoder tensors without a config: {sorted(names - set(configs))}")
    for name, cfg in configs.items():
        try:
            enc = LatentEncoder.from_config(cfg)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"encoder {name!r}: invalid config ({e})") from None
        prefix = f"encoder.{name}."
        state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        expected = enc.state_dict()
        if set(state) != set(expected):
            raise ValueError(f"encoder {name!r}: tensors {sorted(set(expected) ^ set(state))[:4]} missing or unexpected")
        for k, v in expected.items():
            if tuple(state[k].shape) != tuple(v.shape):
                raise ValueError(f"encoder {name!r}: tensor {k!r} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}")
            if not torch.isfinite(state[k]).all():
                raise ValueError(f"encoder {name!r}: tensor {k!r} contains NaN or inf")
        enc.load_state_dict(state)
        enc.eval()
        attach_encoder(model, enc, name)


def leaf_masks(model: HGPLVM, rng: np.random.Generator, batch: int, drop: float) -> torch.Tensor:
    """Column masks (batch, D): each leaf's columns dropped together with probability ``drop`` (at least one
    leaf kept per row)."""
    leaves = list(model.spec.leaves)
    keep = rng.random((batch, len(leaves))) >= drop
    none = ~keep.any(1)
    keep[none, rng.integers(0, len(leaves), int(none.sum()))] = True
    m = torch.zeros(batch, model.num_columns, dtype=torch.bool)
    for i, leaf in enumerate(leaves):
        m[:, model.leaf_columns(leaf).cpu()] = torch.as_tensor(keep[:, i])[:, None]
    return m


def latent_loss_weights(model: HGPLVM, names: Sequence[str]) -> torch.Tensor:
    """Inverse squared lengthscales (capped at 1, as the fitting's optimiser units) of nodes ``names``."""
    return torch.cat([model.nodes[n].lengthscale.detach().clamp(max=1.0).pow(-2).float().cpu() for n in names])


def train_target_encoder(
    model: HGPLVM,
    *,
    hidden: Sequence[int] = (128, 128),
    drop: float = 0.3,
    noise: float = 0.0,
    steps: int = 2000,
    batch: int = 256,
    lr: float = 3e-3,
    seed: int = 0,
    attach: bool = True,
    progress: bool = False,
) -> tuple[LatentEncoder, dict[str, Any]]:
    """The model's own encoder: standardised columns (masked) -> every node's latent.

    Trained on the model's training frames: each sample is a training row with every leaf's columns
    dropped with probability ``drop`` (at least one leaf kept) and Gaussian noise of std ``noise``
    (standardised units) on the rest; the target is the row's training latents. Attached to the model as
    ``"targets"`` (``attach=True``), where ``project(init="encoder")`` finds it.
    """
    if not 0 <= drop < 1:
        raise ValueError(f"drop must be in [0, 1), got {drop}")
    names = list(model.nodes)
    Yn = model.Yn.detach().float().cpu()
    Z = torch.cat([model.nodes[n].X.detach().float().cpu() for n in names], dim=1)
    with torch.random.fork_rng(devices=[]):  # the seed covers the network's initial weights too
        torch.manual_seed(seed)
        enc = LatentEncoder(model.num_columns, [(n, model.nodes[n].latent_dim) for n in names], hidden)

    def sample(rng: np.random.Generator, b: int):
        idx = torch.as_tensor(rng.integers(0, Yn.shape[0], b))
        x = Yn[idx]
        if noise > 0:
            x = x + noise * torch.as_tensor(rng.standard_normal(x.shape), dtype=x.dtype)
        return x, leaf_masks(model, rng, b, drop), Z[idx]

    rec = train_encoder(enc, sample, steps=steps, batch=batch, lr=lr, seed=seed, progress=progress,
                        loss=latent_loss(latent_loss_weights(model, names)))
    if attach:
        attach_encoder(model, enc, TARGETS)
    return enc, rec
