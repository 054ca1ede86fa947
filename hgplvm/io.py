"""Saving and loading: one safetensors file with the JSON config in its header. No pickle.

The file holds every parameter and buffer of the model (latents, raw hyperparameters, the standardised
training data and its centring/scaling), and a JSON config under the header key ``"hgplvm"``: format name
and version, the tree spec, the model options, the data shape and dtype. Loading checks all of it and
refuses a corrupt, truncated or foreign file with :class:`ModelFileError`; saving writes to a temporary
file beside the target and renames it, so a failed save never leaves a half-written model.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .atomic import atomic_write

if TYPE_CHECKING:
    from .model import HGPLVM

__all__ = ["ModelFileError", "save", "load", "to_safetensors", "FORMAT", "FORMAT_VERSION"]

FORMAT = "hgplvm"
FORMAT_VERSION = 1
_DTYPES = {"float64": torch.float64, "float32": torch.float32}


class ModelFileError(ValueError):
    """A model file could not be read: corrupt, truncated, foreign or inconsistent."""


def _config(model: HGPLVM) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "spec": model.spec.to_dict(),
        "options": model.options,
        "num_frames": model.num_frames,
        "num_columns": model.num_columns,
        "dtype": str(model.dtype).removeprefix("torch."),
        "has_times": model._times is not None,
    }


def to_safetensors(model: HGPLVM) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and header metadata :func:`save` writes (for a caller that adds its own header keys
    and writes the file once)."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    return tensors, {FORMAT: json.dumps(_config(model))}


def save(model: HGPLVM, path: str | os.PathLike[str]) -> None:
    """Write ``model`` to ``path`` atomically (temporary file + rename)."""
    from safetensors.torch import save_file

    tensors, meta = to_safetensors(model)
    with atomic_write(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def load(path: str | os.PathLike[str], *, device: torch.device | str | None = None) -> HGPLVM:
    """Read a model written by :func:`save`; raises :class:`ModelFileError` on any inconsistency."""
    from safetensors import SafetensorError, safe_open

    from .model import HGPLVM
    from .spec import TreeSpec

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no model file at {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ModelFileError(f"{path}: not a readable safetensors model file ({e})") from None
    if FORMAT not in meta:
        raise ModelFileError(f"{path}: safetensors file without an hgplvm config header")
    try:
        cfg = json.loads(meta[FORMAT])
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{path}: corrupt config header ({e})") from None
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not an hgplvm model (format {cfg.get('format') if isinstance(cfg, dict) else cfg!r})")
    if cfg.get("version") != FORMAT_VERSION:
        raise ModelFileError(f"{path}: model format version {cfg.get('version')!r}; this library reads {FORMAT_VERSION}")
    try:
        spec = TreeSpec.from_dict(cfg["spec"])
        dtype = _DTYPES[cfg["dtype"]]
        N, D = int(cfg["num_frames"]), int(cfg["num_columns"])
        options = dict(cfg["options"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: invalid config ({e})") from None
    if "Yn" not in tensors or tuple(tensors["Yn"].shape) != (N, D):
        raise ModelFileError(f"{path}: training data missing or not of shape ({N}, {D})")
    kwargs: dict[str, Any] = {}
    if cfg.get("has_times"):
        if "times" not in tensors:
            raise ModelFileError(f"{path}: config says the model has time stamps but the file has none")
        kwargs["times"] = tensors["times"]
    if "sequences" in tensors:
        kwargs["sequences"] = tensors["sequences"].numpy()
    try:
        model = HGPLVM(spec, tensors["Yn"].to(dtype), init="none", dtype=dtype, device=device, **kwargs, **options)
    except ValueError as e:
        raise ModelFileError(f"{path}: stored data do not fit the stored spec ({e})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ModelFileError(f"{path}: tensors do not match the spec (missing {missing[:5]}, unexpected {unexpected[:5]})")
    for k, v in expected.items():
        t = tensors[k]
        if tuple(t.shape) != tuple(v.shape):
            raise ModelFileError(f"{path}: tensor {k!r} has shape {tuple(t.shape)}, expected {tuple(v.shape)}")
        if t.is_floating_point() and "constraint" not in k and not torch.isfinite(t).all():
            raise ModelFileError(f"{path}: tensor {k!r} contains NaN or inf")
    model.load_state_dict({k: t.to(device=model.device) for k, t in tensors.items()})
    return model
