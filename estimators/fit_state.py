"""The state :func:`estimators.fitting.fit_to_joints` hands between its stages: small frozen records.

- :class:`Stage`: one optimisation stage (name, decoder, iterations);
- :class:`Hypotheses`: ``M`` fitted hypotheses (one row each: latents, rigid transform, objective);
- :class:`StageResult`: what one stage run returns (the hypotheses and the objective evaluations);
- :class:`CombinedPose`: the posterior-mean pose of a frame's hypotheses (local rotations, root);
- :class:`FrameFits`: the outcome of the per-frame stages (the best hypothesis of every fitted frame, its
  start, the decoder that decodes it and, with several hypotheses, their combination).

Tensors are torch, rows first; rotations ``(M, 3, 3)`` take the model frame to the camera.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from .decoding import Decoder

__all__ = ["Stage", "Hypotheses", "StageResult", "CombinedPose", "FrameFits"]


@dataclass(frozen=True)
class Stage:
    """One optimisation stage: ``name`` (``"coarse"``, ``"fine"`` or ``"rigid"``), its decoder, iterations."""

    name: str
    decoder: Decoder
    iterations: int


@dataclass(frozen=True, eq=False)
class Hypotheses:
    """``M`` fitted hypotheses: latents ``{group: (M, q)}``, rotation (M, 3, 3), translation (M, 3) and the
    objective (M,) (``inf`` where it is not finite)."""

    latents: Mapping[str, torch.Tensor]
    rotation: torch.Tensor
    translation: torch.Tensor
    objective: torch.Tensor

    def __len__(self) -> int:
        return int(self.rotation.shape[0])

    def take(self, rows: torch.Tensor) -> Hypotheses:
        """The hypotheses of ``rows`` (an index tensor)."""
        return Hypotheses({k: v[rows] for k, v in self.latents.items()}, self.rotation[rows],
                          self.translation[rows], self.objective[rows])

    def where(self, ok: torch.Tensor, other: Hypotheses) -> Hypotheses:
        """Rows where ``ok`` (M,) bool from ``self``, the others from ``other`` (same groups and rows)."""
        z = {k: torch.where(ok[:, None], v, other.latents[k]) for k, v in self.latents.items()}
        return Hypotheses(z, torch.where(ok[:, None, None], self.rotation, other.rotation),
                          torch.where(ok[:, None], self.translation, other.translation),
                          torch.where(ok, self.objective, other.objective))

    def finite_objective(self) -> torch.Tensor:
        """``(M,)`` the objective with non-finite values as ``inf`` (for ranking)."""
        f = self.objective
        return torch.where(torch.isfinite(f), f, torch.full_like(f, float("inf")))


@dataclass(frozen=True, eq=False)
class StageResult:
    """One stage run: the optimised hypotheses and the number of batched objective evaluations."""

    hypotheses: Hypotheses
    evaluations: int


@dataclass(frozen=True, eq=False)
class CombinedPose:
    """The combination of a frame's hypotheses: local rotations (B, J, 3, 3) with the root's in camera space,
    and the root position (B, 3) in camera space."""

    local_rotations: torch.Tensor
    root: torch.Tensor


@dataclass(frozen=True, eq=False)
class FrameFits:
    """The per-frame stages' outcome for ``B`` fitted frames.

    ``best``: each frame's best hypothesis (B rows); ``start_index``: its start's training frame (B,);
    ``decoder``: the last stage's decoder (it decodes ``best``'s latents); ``combined``: the combination of
    the frame's hypotheses (None with one hypothesis, or after sequence smoothing); ``features``: the
    decoder's features of ``best``'s latents where the path already decoded them (else None: decoded again);
    ``points``: their points in the model frame (B, P, 3), the forward kinematics of ``features``, where the path
    already has them (else None); ``pose``: the local rotations (B, J, 3, 3) and root (B, 3) of ``features``
    behind ``points`` (else None).
    """

    best: Hypotheses
    start_index: torch.Tensor
    decoder: Decoder
    combined: CombinedPose | None = None
    features: torch.Tensor | None = None
    points: torch.Tensor | None = None
    pose: tuple[torch.Tensor, torch.Tensor] | None = None
