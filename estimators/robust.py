"""Robust losses of the fitting objective, as functions of squared scaled residual norms.

For a residual ``r`` (in units of the noise scale ``sigma``) and ``s = r^2``: ``"squared"`` ``0.5 s``;
``"huber"`` ``0.5 s`` up to ``|r| = c`` and ``c (|r| - c / 2)`` beyond; ``"geman_mcclure"``
``0.5 s c^2 / (s + c^2)`` (bounded: a gross outlier costs at most ``c^2 / 2``). :func:`irls_weight` is
the weight of iteratively reweighted least squares, ``rho'(s) / (1/2)``.
"""

from __future__ import annotations

import torch

__all__ = ["LOSSES", "check_loss", "rho", "irls_weight"]

#: The robust losses :func:`rho` knows.
LOSSES = ("squared", "huber", "geman_mcclure")


def check_loss(loss: str, scale: float) -> None:
    """Raise ``ValueError`` unless ``loss`` is one of :data:`LOSSES` and ``scale`` is positive."""
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not scale > 0:
        raise ValueError(f"loss_scale must be positive, got {scale}")


def rho(s: torch.Tensor, loss: str, c: float) -> torch.Tensor:
    """Robust loss of squared scaled residual norms ``s`` (any shape) with threshold ``c`` (in sigmas)."""
    if loss == "squared":
        return 0.5 * s
    if loss == "huber":
        r = (s + 1e-12).sqrt()
        return torch.where(r <= c, 0.5 * s, c * (r - 0.5 * c))
    if loss == "geman_mcclure":
        return 0.5 * s * c * c / (s + c * c)
    raise ValueError(f"unknown loss {loss!r}; choose from {LOSSES}")


def irls_weight(s: torch.Tensor, loss: str, c: float) -> torch.Tensor:
    """IRLS weight ``rho'(s) / (1/2)`` of squared residuals ``s`` (1 for the squared loss)."""
    if loss == "squared":
        return torch.ones_like(s)
    if loss == "huber":
        return torch.clamp(c / (s + 1e-12).sqrt(), max=1.0)
    if loss == "geman_mcclure":
        return (c * c / (s + c * c)) ** 2
    raise ValueError(f"unknown loss {loss!r}; choose from {LOSSES}")
