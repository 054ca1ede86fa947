"""Training loop of the stacked hourglass on synthetic RGBD, with safetensors checkpoints.

Every batch is rendered on the fly from the pose pool with the seed ``(seed, step)``, so a run
resumed from a checkpoint sees exactly the batches it would have seen without the interruption
(the network's state, the optimiser's state and the step count are in the checkpoint).
``FrontendTrainer.iter_train`` yields a small frozen state per step; ``run`` (and ``train``) drain it.

Checkpoints are safetensors files (:mod:`estimators.frontend.checkpoint`: the network's tensors, the
optimiser's, and JSON metadata: network config, step, optimiser settings, joint names, depth
normalisation), written atomically; :func:`save_checkpoint` and :func:`load_checkpoint` are re-exported
here.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .checkpoint import read_checkpoint, save_checkpoint
from .depth import DepthNormalisation
from .hourglass import HourglassConfig, StackedHourglass, hourglass_loss
from .synthetic import SyntheticRGBD, TrainingBatch

__all__ = [
    "TrainConfig",
    "TrainState",
    "Checkpoint",
    "FrontendTrainer",
    "train",
    "save_checkpoint",
    "load_checkpoint",
    "resolve_device",
]


@dataclass(frozen=True)
class TrainConfig:
    """Settings of the training loop.

    Parameters
    ----------
    steps : int
        Total optimiser steps (a resumed run continues up to this count).
    batch_size : int
    optimiser : str
        ``"rmsprop"`` (as in Wei Yang's hourglass code) or ``"adam"``.
    lr : float
        Learning rate (2.5e-4 for RMSprop in that code).
    heatmap_weight, sigma : float
        Weight and width (heatmap pixels) of the heatmap cross-entropy (see ``hourglass_loss``).
    seed : int
        Seed of the data stream and of the initial weights.
    checkpoint_every : int
        Steps between checkpoints (the last step always writes one).
    validate_every : int
        Steps between validation losses on a fixed batch (0: never).
    """

    steps: int = 1000
    batch_size: int = 16
    optimiser: str = "rmsprop"
    lr: float = 2.5e-4
    heatmap_weight: float = 0.01
    sigma: float = 1.0
    seed: int = 0
    checkpoint_every: int = 100
    validate_every: int = 50

    def __post_init__(self) -> None:
        if self.optimiser not in ("rmsprop", "adam"):
            raise ValueError(f"TrainConfig.optimiser must be 'rmsprop' or 'adam', got {self.optimiser!r}")
        if self.steps < 0 or self.batch_size < 1 or self.checkpoint_every < 1 or self.validate_every < 0:
            raise ValueError("TrainConfig: steps >= 0, batch_size >= 1, checkpoint_every >= 1, validate_every >= 0")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr must be positive, got {self.lr}")


@dataclass(frozen=True)
class TrainState:
    """One step of training: ``step`` (1-based), training ``loss``, last ``validation`` loss, seconds."""

    step: int
    loss: float
    validation: float | None
    seconds: float


@dataclass
class Checkpoint:
    """A loaded checkpoint: the network, the step, the optimiser state (or None) and extra metadata."""

    model: StackedHourglass
    step: int = 0
    optimiser_state: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"``: the GPU when torch sees one, else the CPU."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _make_optimiser(model: StackedHourglass, config: TrainConfig) -> torch.optim.Optimizer:
    if config.optimiser == "adam":
        return torch.optim.Adam(model.parameters(), lr=config.lr)
    return torch.optim.RMSprop(model.parameters(), lr=config.lr)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (no pickle: a file cannot run code)."""
    raw = read_checkpoint(path)
    model = StackedHourglass.from_checkpoint(raw, path, map_location)
    return Checkpoint(model, raw.step, raw.optimiser_state, raw.extra)


def _to_device(batch: TrainingBatch, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(batch.input).to(device), torch.from_numpy(batch.target.astype(np.float32)).to(device)


class FrontendTrainer:
    """Sets up (or resumes) a network and its optimiser, then trains it step by step.

    Parameters
    ----------
    data : SyntheticRGBD
        The pose pool and view sampling that batches are rendered from.
    config : TrainConfig
        When resuming, its ``lr`` replaces the checkpoint's (the rest of the optimiser's state is kept).
    network : HourglassConfig
        Architecture of a fresh network (ignored when resuming; ``num_joints`` is set from the data).
    checkpoint : path, optional
        Where checkpoints are written; with ``resume`` and an existing file, training continues from it
        (:func:`estimators.frontend.checkpoint.read_settings` reads its architecture and optimiser settings).
    device : "auto", "cpu", "cuda", ...
    normalisation : DepthNormalisation
    validation : TrainingBatch, optional
        A fixed batch for the validation loss (last stack only).

    Attributes
    ----------
    model : StackedHourglass
    step : int
        Steps done so far (from the checkpoint when resumed).
    """

    def __init__(
        self,
        data: SyntheticRGBD,
        config: TrainConfig | None = None,
        *,
        network: HourglassConfig | None = None,
        checkpoint: str | Path | None = None,
        resume: bool = True,
        device: str | torch.device = "auto",
        normalisation: DepthNormalisation | None = None,
        validation: TrainingBatch | None = None,
    ) -> None:
        self.data = data
        self.config = config = config or TrainConfig()
        self.normalisation = normalisation = normalisation or DepthNormalisation()
        self.device = resolve_device(device)
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.validation = validation
        self.step = 0
        opt_state = None
        if self.checkpoint is not None and resume and self.checkpoint.is_file():
            ck = load_checkpoint(self.checkpoint)
            self.model, self.step, opt_state = ck.model, ck.step, ck.optimiser_state
            if self.model.config.num_joints != data.labels.size:
                raise ValueError(
                    f"FrontendTrainer: checkpoint {checkpoint} predicts {self.model.config.num_joints} joints, "
                    f"the data has {data.labels.size}"
                )
        else:
            torch.manual_seed(config.seed)
            base = network or HourglassConfig()
            ratio = normalisation.max_root_depth / (2 * normalisation.max_offset)
            fields = {**asdict(base), "num_joints": int(data.labels.size), "root": normalisation.root, "depth_ratio": ratio}
            self.model = StackedHourglass(HourglassConfig(**fields))
        self.model.to(self.device)
        self.optimiser = _make_optimiser(self.model, config)
        if opt_state is not None:
            if opt_state["type"] != type(self.optimiser).__name__:
                raise ValueError(
                    f"FrontendTrainer: checkpoint has a {opt_state['type']} state, the config asks for {config.optimiser}"
                )
            self.optimiser.load_state_dict({"state": opt_state["state"], "param_groups": opt_state["param_groups"]})
            for group in self.optimiser.param_groups:  # the config's learning rate, not the checkpoint's
                group["lr"] = config.lr
        self.extra = {
            "joint_names": list(data.label_names),
            "normalisation": asdict(normalisation),
            "train_config": asdict(config),
            "camera": data.camera.to_dict(),
        }
        self._loss_kw: dict[str, Any] = {
            "heatmap_weight": config.heatmap_weight,
            "sigma": config.sigma,
            "depth_scale": normalisation.scale,
            "input_size": self.model.config.input_size,
            "config": self.model.config,
        }

    def validation_loss(self) -> float | None:
        """Loss of the last stack on the validation batch (None without one)."""
        if self.validation is None:
            return None
        self.model.eval()
        with torch.no_grad():
            vx, vy = _to_device(self.validation, self.device)
            return float(hourglass_loss(self.model(vx)[-1:], vy, **self._loss_kw))

    def save(self, path: str | Path | None = None) -> None:
        """Write a checkpoint (to the trainer's checkpoint path by default)."""
        target = path if path is not None else self.checkpoint
        if target is None:
            raise ValueError("FrontendTrainer.save: no path given and no checkpoint path set")
        save_checkpoint(target, self.model, self.optimiser, self.step, self.extra)

    def iter_train(self) -> Iterator[TrainState]:
        """Train up to ``config.steps``, yielding a :class:`TrainState` per step."""
        config = self.config
        last_val = None
        while self.step < config.steps:
            step = self.step + 1
            t0 = time.perf_counter()
            self.model.train()
            batch = self.data.training_batch(config.batch_size, seed=[config.seed, step], normalisation=self.normalisation)
            x, y = _to_device(batch, self.device)
            loss = hourglass_loss(self.model(x), y, **self._loss_kw)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"FrontendTrainer: non-finite loss at step {step}")
            self.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            self.optimiser.step()
            self.step = step
            if config.validate_every and (step % config.validate_every == 0 or step == config.steps):
                last_val = self.validation_loss()
            if self.checkpoint is not None and (step % config.checkpoint_every == 0 or step == config.steps):
                self.save()
            yield TrainState(step, float(loss.detach()), last_val, time.perf_counter() - t0)

    def run(self, progress: bool = True) -> list[TrainState]:
        """Drain :meth:`iter_train` behind a progress bar."""
        states = []
        with tqdm(total=self.config.steps, initial=self.step, disable=not progress, desc="train frontend", unit="step") as bar:
            for state in self.iter_train():
                states.append(state)
                bar.update(1)
                post = {"loss": f"{state.loss:.4f}"}
                if state.validation is not None:
                    post["val"] = f"{state.validation:.4f}"
                bar.set_postfix(post)
        return states


def train(
    data: SyntheticRGBD, config: TrainConfig | None = None, *, progress: bool = True, **kwargs: Any
) -> tuple[StackedHourglass, list[TrainState]]:
    """Train (or resume) with a :class:`FrontendTrainer`; returns the network and the step states."""
    trainer = FrontendTrainer(data, config, **kwargs)
    states = trainer.run(progress=progress)
    return trainer.model, states
