"""The frontend's checkpoint file format (safetensors, no pickle: a file cannot run code when loaded).

A checkpoint holds the network's tensors under ``model.``, the optimiser's tensors under
``optim.<param>.<name>``, and JSON metadata: ``format``, the network ``config``, the ``step``, the
optimiser's settings and scalars, and ``extra`` (joint names, depth normalisation, ...). This module
knows the file only; :meth:`estimators.frontend.hourglass.StackedHourglass.load` and
:func:`estimators.frontend.hourglass.load_checkpoint` build the network from it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from safetensors import safe_open

from .._files import atomic_write

__all__ = ["FORMAT", "CheckpointFile", "save_checkpoint", "read_checkpoint", "read_settings"]

FORMAT = "hgplvm-frontend-hourglass/1"


class _Config(Protocol):
    def to_json(self) -> str: ...


class _Network(Protocol):
    @property
    def config(self) -> _Config: ...

    def state_dict(self) -> dict[str, Any]: ...


@dataclass
class CheckpointFile:
    """The contents of a checkpoint: the network's config (JSON) and tensors, the step, the optimiser
    state (or None) and the extra metadata."""

    config: str
    model_state: dict[str, torch.Tensor]
    step: int = 0
    optimiser_state: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: str | Path,
    model: _Network,
    optimiser: torch.optim.Optimizer | None = None,
    step: int = 0,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write network (and optimiser) state to a safetensors file atomically."""
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    meta: dict[str, str] = {
        "format": FORMAT,
        "config": model.config.to_json(),
        "step": str(int(step)),
        "extra": json.dumps(extra or {}),
    }
    if optimiser is not None:
        state = optimiser.state_dict()
        scalars: dict[str, dict[str, Any]] = {}
        for pid, pstate in state["state"].items():
            for name, value in pstate.items():
                if torch.is_tensor(value):
                    tensors[f"optim.{pid}.{name}"] = value.detach().cpu().contiguous().clone()
                else:
                    scalars.setdefault(str(pid), {})[name] = value
        meta["optimiser"] = json.dumps({"param_groups": state["param_groups"], "scalars": scalars,
                                        "type": type(optimiser).__name__})
    with atomic_write(path, suffix=".safetensors.tmp") as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def _open(path: str | Path, tensors: bool) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"load_checkpoint: no file {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            values = {k: f.get_tensor(k) for k in f.keys()} if tensors else {}
    except Exception as err:  # safetensors raises its own error types
        raise ValueError(f"load_checkpoint: {path} is not a safetensors file: {err}") from err
    if meta.get("format") != FORMAT:
        raise ValueError(f"load_checkpoint: {path} is not a frontend checkpoint (format {meta.get('format')!r})")
    return meta, values


def read_settings(path: str | Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The network config (a dict) and the optimiser's settings (``{"type", "param_groups"}``, or None
    without an optimiser state) of a checkpoint, read from its metadata without loading any tensor."""
    meta, _ = _open(path, tensors=False)
    opt = json.loads(meta["optimiser"]) if "optimiser" in meta else None
    return json.loads(meta["config"]), None if opt is None else {"type": opt["type"], "param_groups": opt["param_groups"]}


def read_checkpoint(path: str | Path) -> CheckpointFile:
    """Read a file written by :func:`save_checkpoint` (``ValueError`` naming the file if it is not one)."""
    meta, tensors = _open(path, tensors=True)
    state = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    opt_state = None
    if "optimiser" in meta:
        info = json.loads(meta["optimiser"])
        per: dict[int, dict[str, Any]] = {}
        for k, v in tensors.items():
            if k.startswith("optim."):
                _, pid, name = k.split(".", 2)
                per.setdefault(int(pid), {})[name] = v
        for pid, values in info["scalars"].items():
            per.setdefault(int(pid), {}).update(values)
        opt_state = {"state": per, "param_groups": info["param_groups"], "type": info["type"]}
    return CheckpointFile(meta["config"], state, int(meta.get("step", 0)), opt_state,
                          json.loads(meta.get("extra", "{}")))
