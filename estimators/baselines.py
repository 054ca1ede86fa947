"""Baseline motion priors fitted through the same code as the H-GPLVM.

- :class:`PCAPrior`: probabilistic PCA of the same features, scaled as the H-GPLVM scales them (columns
  centred, each leaf divided by its RMS); a pose is ``mean + (c * sqrt(variances)) @ components`` with
  ``c ~ N(0, I)``; fitted with the coefficients free.
- :class:`PoseLibrary`: a set of training poses (features) without a model; fitting with ``free="none"``
  picks the training pose whose joints best match after a rigid alignment (nearest neighbour).
- :func:`flat_model`: the flat GPLVM (one node over all columns) trained on a model's own training frames.

This module is a leaf of :mod:`estimators`: the functions that build a baseline from a trained model see
it through :class:`PriorBundle` (a prior with its feature layout; :class:`estimators.dog.DogModel` is one)
and return the same kind of bundle (:meth:`PriorBundle.with_prior`), so nothing here imports
:mod:`estimators.dog`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, TypeVar

import numpy as np
import torch

from hgplvm.atomic import atomic_write
from skeleton import Motion
from skeleton.features import FeatureLayout

__all__ = ["PCAPrior", "PoseLibrary", "PriorBundle", "pca_model", "flat_model", "pose_library"]


class PriorBundle(Protocol):
    """A motion prior with its feature layout (what the baseline builders read and return)."""

    prior: Any
    layout: FeatureLayout

    def training_features(self) -> torch.Tensor:
        """``(N, D)`` the prior's training features in the layout's units."""
        ...

    def with_prior(self: _B, prior: Any, info: dict[str, Any]) -> _B:
        """The same kind of bundle with another prior over the same layout."""
        ...


_B = TypeVar("_B", bound=PriorBundle)

_KEY = "estimators_pca"


def _scale_like_tree(Y: torch.Tensor, leaves: Mapping[str, tuple[int, int]] | None) -> tuple[torch.Tensor, torch.Tensor]:
    mean = Y.mean(0)
    Yc = Y - mean
    scale = torch.ones(Y.shape[1], dtype=Y.dtype)
    if leaves:
        for a, b in leaves.values():
            scale[a:b] = Yc[:, a:b].pow(2).mean().sqrt().clamp_min(1e-12)
    return mean, scale


class PCAPrior:
    """Probabilistic PCA of feature rows (see the module docstring).

    Parameters
    ----------
    Y
        ``(N, D)`` training features.
    num_components
        ``k`` (at most ``min(N - 1, D)``).
    leaves
        Part name -> ``(start, stop)`` columns, for the per-leaf RMS scaling (None: centring only).

    Attributes
    ----------
    Y_mean, Y_scale : (D,)
    Yn : (N, D) standardised training features
    components : (k, D) orthonormal rows (standardised units)
    variances : (k,) variance along each component
    coefficients : (N, k) the training rows' coefficients (in standard deviations)
    """

    def __init__(self, Y: Any, num_components: int, leaves: Mapping[str, tuple[int, int]] | None = None) -> None:
        Y = torch.as_tensor(np.asarray(Y, dtype=np.float64)) if not isinstance(Y, torch.Tensor) else Y.double()
        if Y.ndim != 2 or not torch.isfinite(Y).all():
            raise ValueError(f"PCA needs finite (N, D) features, got shape {tuple(Y.shape)}")
        N, D = Y.shape
        k = int(num_components)
        if not 1 <= k <= min(N - 1, D):
            raise ValueError(f"num_components must be in [1, {min(N - 1, D)}], got {num_components}")
        self.leaves = {k_: (int(a), int(b)) for k_, (a, b) in (leaves or {}).items()}
        self.Y_mean, self.Y_scale = _scale_like_tree(Y, self.leaves)
        self.Yn = (Y - self.Y_mean) / self.Y_scale
        _, S, Vt = torch.linalg.svd(self.Yn, full_matrices=False)
        self.components = Vt[:k].contiguous()
        self.variances = (S[:k] ** 2 / (N - 1)).clamp_min(1e-12)
        self.coefficients = (self.Yn @ self.components.T) / self.variances.sqrt()
        self.residual_variance = float((S[k:] ** 2).sum() / ((N - 1) * max(D - k, 1))) if k < D else 0.0

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def num_columns(self) -> int:
        return int(self.Yn.shape[1])

    @property
    def num_frames(self) -> int:
        return int(self.Yn.shape[0])

    def to_safetensors(self) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        """The tensors (the training features) and header metadata :meth:`save` writes."""
        Y = (self.Yn * self.Y_scale + self.Y_mean).contiguous()
        return {"Y": Y}, {_KEY: json.dumps({"num_components": self.num_components, "leaves": self.leaves})}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Safetensors file with the training features (the PCA is recomputed on load)."""
        from safetensors.torch import save_file

        tensors, meta = self.to_safetensors()
        with atomic_write(path) as tmp:
            save_file(tensors, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PCAPrior:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            if _KEY not in meta or "Y" not in f.keys():
                raise ValueError(f"{path}: not a PCA prior file")
            cfg = json.loads(meta[_KEY])
            Y = f.get_tensor("Y")
        return cls(Y, int(cfg["num_components"]), {k: tuple(v) for k, v in cfg["leaves"].items()})


class PoseLibrary:
    """Training poses as features, without a model (for the nearest-neighbour baseline)."""

    def __init__(self, Y: Any) -> None:
        Y = torch.as_tensor(np.asarray(Y, dtype=np.float64)) if not isinstance(Y, torch.Tensor) else Y.double()
        if Y.ndim != 2 or Y.shape[0] < 1 or not torch.isfinite(Y).all():
            raise ValueError(f"a pose library needs finite (N, D) features, got shape {tuple(Y.shape)}")
        self.Y_mean = torch.zeros(Y.shape[1], dtype=Y.dtype)
        self.Y_scale = torch.ones(Y.shape[1], dtype=Y.dtype)
        self.Yn = Y

    @property
    def num_columns(self) -> int:
        return int(self.Yn.shape[1])

    @property
    def num_frames(self) -> int:
        return int(self.Yn.shape[0])


def pca_model(dog_model: _B, num_components: int) -> _B:
    """A :class:`~estimators.dog.DogModel` with a PCA prior on ``dog_model``'s own training frames."""
    prior = PCAPrior(dog_model.training_features(), num_components, dog_model.layout.part_columns)
    return dog_model.with_prior(prior, {"num_frames": prior.num_frames, "num_components": num_components})


def pose_library(dog_model: _B, motions: Sequence[Motion] | None = None, every: int = 1) -> _B:
    """A :class:`~estimators.dog.DogModel` holding poses: ``dog_model``'s training frames, or every
    ``every``-th frame of ``motions`` (of the model's skeleton)."""
    Y: torch.Tensor | np.ndarray
    if motions is None:
        Y = dog_model.training_features()
    else:
        Y = np.concatenate([dog_model.layout.to_features(m.subsample(every))[0] for m in motions])
    lib = PoseLibrary(Y)
    return dog_model.with_prior(lib, {"num_frames": lib.num_frames})


def flat_model(dog_model: _B, latent_dim: int, *, max_iter: int = 300, progress: bool = False,
               options: Mapping[str, Any] | None = None) -> _B:
    """The flat GPLVM (one node, ``latent_dim``) on ``dog_model``'s own training frames, trained by L-BFGS.

    The model options default to those of ``dog_model``'s prior (when it is an H-GPLVM).
    """
    from hgplvm import HGPLVM, TreeSpec

    Y = dog_model.training_features()
    opts = dict(getattr(dog_model.prior, "options", {}) or {})
    if opts.get("dynamics"):  # the same dynamics, on the flat model's one node
        opts["dynamics"] = {**opts["dynamics"], "nodes": ["root"]}
    opts.update(options or {})
    seq = getattr(dog_model.prior, "sequences", None)
    times = getattr(dog_model.prior, "times", None) if getattr(dog_model.prior, "_times", None) else None
    model = HGPLVM(TreeSpec.flat(Y.shape[1], latent_dim), Y, times=None if times is None else times.numpy(),
                   sequences=None if seq is None else seq.numpy(), **opts)
    t0 = time.perf_counter()
    states = model.fit(max_iter=max_iter, progress=progress)
    info = {"num_frames": int(Y.shape[0]), "latent_dim": int(latent_dim), "max_iter": int(max_iter),
            "iterations": int(states[-1].step) if states else 0,
            "status": states[-1].status if states else "none", "train_seconds": time.perf_counter() - t0}
    return dog_model.with_prior(model, info)
