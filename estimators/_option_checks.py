"""Field checks shared by the training option dataclasses (:class:`~estimators.dog_encoder.EncoderTrainOptions`,
:class:`~estimators.completion.CompletionOptions`): a ValueError naming the field and its value."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np


def _whole(v: Any, low: int = 1) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and int(v) >= low


def _real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))


def _widths(v: Any) -> bool:
    return isinstance(v, (Sequence, np.ndarray)) and not isinstance(v, str) and len(v) > 0 and all(map(_whole, v))


def check_fields(o: Any, counts: dict[str, int], positive: Sequence[str], amounts: Sequence[str],
                 widths: Sequence[str], flags: Sequence[str]) -> None:
    """Unless ``counts`` (name: minimum) are integers (no bools) >= that, ``positive`` finite > 0, ``amounts``
    finite >= 0, ``widths`` non-empty sequences of integers >= 1 and ``flags`` bools: a ValueError naming the
    field of ``o`` and its value."""
    checks = [(n, _whole(getattr(o, n), k), f"an integer >= {k}") for n, k in counts.items()]
    checks += [(n, _real(getattr(o, n)) and getattr(o, n) > 0, "a finite number > 0") for n in positive]
    checks += [(n, _real(getattr(o, n)) and getattr(o, n) >= 0, "a finite number >= 0") for n in amounts]
    checks += [(n, _widths(getattr(o, n)), "a non-empty sequence of integers >= 1") for n in widths]
    checks += [(n, isinstance(getattr(o, n), bool), "True or False") for n in flags]
    for n, ok, what in checks:
        if not ok:
            raise ValueError(f"{type(o).__name__}.{n} must be {what}, got {getattr(o, n)!r}")
