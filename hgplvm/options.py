"""The model options (:data:`DEFAULT_OPTIONS`) and their checks (:func:`check_options`); saved with the model."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

__all__ = ["DEFAULT_OPTIONS", "check_options"]

#: Model options and their defaults. They are saved with the model. See ``bench/RESULTS.md`` ("hgplvm:
#: degeneracies") for the measurement behind the lengthscale defaults.
DEFAULT_OPTIONS: dict[str, Any] = {
    "scaling": "leaf",  # "leaf" | "column" | "none"
    "noise_floor": 1e-6,
    "lengthscale_floor": None,
    "lengthscale_prior": {"type": "gamma", "concentration": 2.0, "rate": 2.0},
    "time_lengthscale": None,  # gp_time root prior: lengthscale in time units (None: 5 median frame steps)
    "time_noise": 1e-3,  # gp_time root prior: white-noise variance added to the time kernel
    "standardise_latents": True,  # pin non-root latents to zero mean, unit variance (see hgplvm.node)
    "sparse_method": "vfe",  # nodes with "inducing" in the spec: "vfe" | "dtc" | "fitc" (see hgplvm.sparse)
    "dynamics": None,  # GP dynamics on node latents (see hgplvm.dynamics.dynamics_config); None: none
}


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_prior(v: Any) -> str | None:
    if v is None:
        return None
    if not isinstance(v, Mapping):
        return "must be null or a mapping such as {'type': 'gamma', 'concentration': 2, 'rate': 2}"
    fields = {"gamma": {"concentration": True, "rate": True}, "lognormal": {"loc": False, "scale": True}}
    kind = v.get("type")
    if not isinstance(kind, str) or kind not in fields:
        return f"has type {kind!r:.40}; use 'gamma' or 'lognormal'"
    want = fields[kind]
    if set(v) != {"type", *want}:
        return f"of type {kind!r} needs exactly the keys {sorted(want)} (and 'type'), got {sorted(map(str, v))[:6]}"
    for k, positive in want.items():
        x = v[k]
        if not _finite_number(x) or (positive and not x > 0):
            return f"{k!r} must be a {'positive ' if positive else ''}finite number, got {x!r:.40}"
    return None


def _check_sparse_method(v: Any) -> str | None:
    from .sparse import SPARSE_METHODS

    return None if isinstance(v, str) and v in SPARSE_METHODS else f"names an unknown sparse method; choose one of {SPARSE_METHODS}"


#: One check per option: returns None when the value is good, else what is wrong. Options without a check
#: here (added by other modules to :data:`DEFAULT_OPTIONS`) are passed through unchecked.
_OPTION_CHECKS: dict[str, Any] = {
    "scaling": lambda v: None if v in ("leaf", "column", "none") else "must be 'leaf', 'column' or 'none'",
    "noise_floor": lambda v: None if _finite_number(v) and 0 < v < 1e10 else "must be a positive finite number",
    "lengthscale_floor": lambda v: None if v is None or (_finite_number(v) and 0 <= v < 1e10)
    else "must be null or a finite number >= 0",
    "lengthscale_prior": _check_prior,
    "time_lengthscale": lambda v: None if v is None or (_finite_number(v) and v > 0)
    else "must be null or a positive finite number",
    "time_noise": lambda v: None if _finite_number(v) and 0 < v <= 1 else "must be a number in (0, 1]",
    "standardise_latents": lambda v: None if isinstance(v, bool) else "must be true or false",
    "sparse_method": _check_sparse_method,
}


def check_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """:data:`DEFAULT_OPTIONS` updated with ``options``, every value checked.

    Raises
    ------
    ValueError
        Naming the option: an unknown name, a wrong type, a non-finite or out-of-range number.
    """
    if not isinstance(options, Mapping):
        raise ValueError(f"model options must be a mapping, got {type(options).__name__}")
    unknown = set(options) - set(DEFAULT_OPTIONS)
    if unknown:
        raise ValueError(f"unknown model options {sorted(map(str, unknown))[:5]}; known: {sorted(DEFAULT_OPTIONS)}")
    out = {**DEFAULT_OPTIONS, **options}
    for k, v in options.items():
        check = _OPTION_CHECKS.get(k)
        problem = check(v) if check is not None else None
        if problem:
            raise ValueError(f"model option {k!r} {problem}, got {v!r:.60}" if "got" not in problem
                             else f"model option {k!r} {problem}")
    return out
