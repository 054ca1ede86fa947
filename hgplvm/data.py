"""Checks of the training data: real, finite numbers, columns that vary within range, integer sequence ids."""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from .spec import TreeSpec

__all__ = ["as_real_tensor", "robust_rms", "sequence_ids", "check_times", "standardise", "CONSTANT_TOL", "MIN_SPREAD", "MAX_SPREAD"]


def as_real_tensor(Y: Any, dtype: torch.dtype, device: Any, what: str) -> torch.Tensor:
    """``Y`` as a real floating tensor; complex, boolean and non-numeric input is refused (not cast)."""
    if isinstance(Y, torch.Tensor):
        if Y.is_complex() or Y.dtype == torch.bool:
            raise ValueError(f"{what} must be real numbers, got a {Y.dtype} tensor")
        return Y.detach().to(dtype=dtype, device=device)
    arr = np.asarray(Y) if not isinstance(Y, np.ndarray) else Y
    if arr.dtype == object and arr.size:
        try:
            arr = np.asarray(arr.tolist(), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{what} must be a numeric array: {e}") from None
    if arr.dtype.kind not in "iuf" and not (arr.dtype == object and not arr.size):
        raise ValueError(f"{what} must be real numbers, got an array of dtype {arr.dtype}")
    return torch.as_tensor(arr.astype(np.float64, copy=False), dtype=dtype, device=device)


#: Columns whose values vary (``max |y - mean|``) by no more than this fraction of their magnitude (or of the
#: largest magnitude in Y) never move: they are modelled as constant (their standardised targets are
#: exactly zero). Columns that do vary must
#: vary by at least :data:`MIN_SPREAD` and at most :data:`MAX_SPREAD` (squares of Y's units must be finite).
CONSTANT_TOL = 1e-12
MIN_SPREAD = 1e-150
MAX_SPREAD = 1e150


def robust_rms(Yc: torch.Tensor) -> torch.Tensor:
    """RMS over all entries without under- or overflow in the squares."""
    m = Yc.abs().amax()
    if not m > 0:
        return m
    if 1e-100 < m < 1e100:  # the plain formula (bitwise what models trained before this check used)
        return Yc.pow(2).mean().sqrt()
    return m * (Yc / m).pow(2).mean().sqrt()


def sequence_ids(sequences: Any) -> np.ndarray:
    """Integer sequence ids (N,) from integers or integral floats; NaN, fractions, strings refused."""
    if isinstance(sequences, torch.Tensor):
        sequences = sequences.detach().cpu().numpy()
    a = np.asarray(sequences).reshape(-1)
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "f" or (a.dtype == object and a.size):
        try:
            f = a.astype(np.float64)
        except (TypeError, ValueError):
            raise ValueError("sequences must be integer ids") from None
        bad = ~np.isfinite(f) | (f != np.round(f)) | (np.abs(f) > 2**62)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"sequences must be integer ids; entry {i} is {a[i]!r}")
        return f.astype(np.int64)
    if a.size == 0:
        return a.astype(np.int64)
    raise ValueError(f"sequences must be integer ids, got an array of dtype {a.dtype}")


def check_times(times: Any, N: int, dtype: torch.dtype, device: Any) -> torch.Tensor:
    """Frame time stamps (N,) as a tensor: ``N`` finite values whose differences do not overflow."""
    tt = as_real_tensor(times, dtype, device, "times").reshape(-1)
    if tt.shape[0] != N or not torch.isfinite(tt).all():
        raise ValueError(f"times must be {N} finite values, got shape {tuple(tt.shape)}")
    span = tt.max() - tt.min()
    if not torch.isfinite(span):
        raise ValueError(f"times span {float(tt.min()):.3g} .. {float(tt.max()):.3g}: the differences "
                         "overflow; use time stamps in seconds or frames")
    return tt


def standardise(Yt: torch.Tensor, spec: TreeSpec, scaling: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                                           tuple[int, ...]]:
    """Centre the columns of ``Yt`` (N, D) and scale them: by the RMS of each leaf's centred columns
    (``scaling="leaf"``), by each column's standard deviation (``"column"``) or not (``"none"``).

    Returns ``(mean (D,), scale (D,), standardised Y (N, D), constant columns)``: constant columns (see
    :data:`CONSTANT_TOL`) come out exactly zero. Raises ``ValueError`` for a column that varies outside
    [:data:`MIN_SPREAD`, :data:`MAX_SPREAD`] or a Y where every column is constant; warns
    (``TrainingWarning``) naming the leaves that never move.
    """
    N, D = Yt.shape
    mean = Yt.mean(0)
    Yc = Yt - mean
    spread = Yc.abs().amax(0)
    # rounding noise scales with the data's magnitude, not only the column's (a column that is 0 up to
    # rounding has |y| ~ 1e-17 too), so the tolerance is relative to the larger of the two
    magnitude = Yt.abs().amax(0)
    constant = spread <= CONSTANT_TOL * torch.maximum(magnitude, magnitude.max())
    Yc[:, constant] = 0.0
    odd = ~constant & ((spread < MIN_SPREAD) | (spread > MAX_SPREAD))
    if odd.any():
        c = int(odd.nonzero()[0])
        raise ValueError(
            f"column {c} of Y varies by {float(spread[c]):.3g} (max |y - mean|): outside "
            f"[{MIN_SPREAD:g}, {MAX_SPREAD:g}]; rescale the data"
        )
    constant_columns = tuple(int(c) for c in constant.nonzero().reshape(-1).tolist())
    scale = torch.ones(D, dtype=Yt.dtype, device=Yt.device)
    if scaling == "column":
        std = Yc.std(0)
        for c in (~constant).nonzero().reshape(-1).tolist():
            scale[c] = std[c] if 0 < std[c] < math.inf else (
                robust_rms(Yc[:, c] - Yc[:, c].mean()) * math.sqrt(N / max(N - 1, 1)))
    elif scaling == "leaf":
        for leaf in spec.leaves:
            cols = list(spec[leaf].columns)
            rms = robust_rms(Yc[:, cols])
            if rms > 0:
                scale[cols] = rms
    frozen = [leaf for leaf in spec.leaves if bool(constant[list(spec[leaf].columns)].all())]
    if len(frozen) == len(spec.leaves):
        raise ValueError("Y does not vary: every column is constant (nothing to model)")
    if frozen:
        from .training import TrainingWarning

        warnings.warn(f"leaves {frozen} never move (their columns are constant): modelled as constant",
                      TrainingWarning, stacklevel=3)  # at the model's constructor
    return mean, scale, Yc / scale, constant_columns
