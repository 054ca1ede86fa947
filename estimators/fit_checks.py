"""The checks of :func:`~estimators.fitting.fit_to_joints`' input: joints and confidences, the skeleton, the
options. Each raises ``ValueError`` naming what is wrong and where."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch

from hgplvm.projection import MISSING
from skeleton import Skeleton

from .fit_options import FitOptions
from .robust import check_loss

__all__ = ["DTYPES", "check_joints", "check_skeleton", "resolve_options"]

#: FitOptions.dtype / gp_dtype names -> torch dtypes
DTYPES = {"float64": torch.float64, "float32": torch.float32}


def check_joints(joints: Any, confidence: Any, sk: Skeleton) -> tuple[np.ndarray, np.ndarray | None]:
    """The joints (T, P, 3) and confidences (T, P) or None as float64 arrays; ValueError naming what is wrong."""
    for what, arr in (("joints", joints), ("confidence", confidence)):  # no silent cast of bool/complex
        if isinstance(arr, torch.Tensor):
            bad = arr.is_complex() or arr.dtype == torch.bool
        else:
            bad = arr is not None and np.asarray(arr).dtype.kind in "bcSUV"
        if bad:
            raise ValueError(f"{what} must be a numeric array of real numbers, got dtype {getattr(arr, 'dtype', np.asarray(arr).dtype)}")
    try:
        X = np.array(joints, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"joints must be a numeric array (T, P, 3): {e}") from None
    if X.ndim == 2 and X.shape[-1] == 3:
        X = X[None]
    J, E = sk.num_joints, sk.num_end_sites
    allowed = f"{J} (joints)" + (f" or {J + E} (joints then end sites)" if E else "")
    if X.ndim != 3 or X.shape[-1] != 3:
        raise ValueError(f"joints must have shape (T, P, 3) with P = {allowed}, got {X.shape}")
    if X.shape[1] not in (J, J + E):
        raise ValueError(f"joints have {X.shape[1]} points per frame but the model's skeleton has {allowed}")
    if X.shape[0] == 0:
        raise ValueError("joints have no frames")
    if np.isinf(X).any():
        t, j = np.argwhere(np.isinf(X).any(-1))[0]
        raise ValueError(f"joint {j} of frame {t} has an infinite coordinate (use NaN for a missing joint)")
    nan = np.isnan(X)
    part = nan.any(-1) & ~nan.all(-1)
    if part.any():
        t, j = np.argwhere(part)[0]
        raise ValueError(f"joint {j} of frame {t} has some NaN coordinates but not all "
                         "(a missing joint must be NaN in x, y and z)")
    return X, None if confidence is None else _check_confidence(confidence, X.shape[:2])


def _check_confidence(confidence: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The confidences as a float64 array of ``shape`` (T, P): finite and >= 0."""
    try:
        C = np.array(confidence, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"confidence must be a numeric array (T, P): {e}") from None
    if C.ndim == 1 and shape[0] == 1:
        C = C[None]
    if C.shape != shape:
        raise ValueError(f"confidence must have shape {shape} (frames, points), got {C.shape}")
    if not np.isfinite(C).all():
        t, j = np.argwhere(~np.isfinite(C))[0]
        raise ValueError(f"confidence of joint {j} in frame {t} is not finite")
    if (C < 0).any():
        t, j = np.argwhere(C < 0)[0]
        raise ValueError(f"confidence of joint {j} in frame {t} is negative ({C[t, j]})")
    return C


def check_skeleton(model_sk: Skeleton, sk: Skeleton | None) -> Skeleton:
    if sk is None:
        return model_sk
    if not isinstance(sk, Skeleton):
        raise ValueError(f"skeleton must be a skeleton.Skeleton, got {type(sk).__name__}")
    if sk.names != model_sk.names or not np.array_equal(sk.parents, model_sk.parents) or \
            not np.array_equal(sk.end_site_parents, model_sk.end_site_parents):
        raise ValueError(
            f"the skeleton ({sk.num_joints} joints, {list(sk.names)[:4]}...) is not the one the model was "
            f"trained on ({model_sk.num_joints} joints, {list(model_sk.names)[:4]}...)"
        )
    return sk


def _check_encoder_options(opt: FitOptions) -> None:
    if opt.encoder_residual not in ("auto", "all", "unseen", "none"):
        raise ValueError("fit option encoder_residual must be 'auto', 'all', 'unseen' or 'none', got "
                         f"{opt.encoder_residual!r}")
    if isinstance(opt.encoder_members, bool) or not isinstance(opt.encoder_members, int) or opt.encoder_members < 0:
        raise ValueError(f"fit option encoder_members must be an integer >= 0 (0: all), got {opt.encoder_members!r}")
    if not isinstance(opt.report_objective, bool):
        raise ValueError(f"fit option report_objective must be true or false, got {opt.report_objective!r}")


def _check_options(opt: FitOptions) -> None:
    if opt.free not in ("all", "root", "none"):
        raise ValueError(f"free must be 'all', 'root' or 'none', got {opt.free!r}")
    if opt.rotation not in ("yaw", "full"):
        raise ValueError(f"rotation must be 'yaw' or 'full', got {opt.rotation!r}")
    check_loss(opt.loss, opt.loss_scale)
    if opt.starts < 1 or opt.candidates < 1:
        raise ValueError(f"starts and candidates must be >= 1, got {opt.starts}, {opt.candidates}")
    if opt.starts > opt.candidates:  # the starts are the best of the candidates: it ran `candidates` of them
        raise ValueError(f"starts ({opt.starts}) are chosen among candidates ({opt.candidates}): starts <= candidates")
    if opt.prior_weight < 0 or opt.smoothness < 0:
        raise ValueError("prior_weight and smoothness must be >= 0")
    for name in ("dtype", "gp_dtype"):
        if getattr(opt, name) not in DTYPES:
            raise ValueError(f"{name} must be 'float64' or 'float32', got {getattr(opt, name)!r}")
    if opt.combine not in ("mean", "softmin", "parts"):
        raise ValueError(f"combine must be 'mean', 'softmin' or 'parts', got {opt.combine!r}")
    if not opt.temperature > 0:
        raise ValueError(f"temperature must be positive, got {opt.temperature}")
    if opt.min_visible < 1:
        raise ValueError(f"min_visible must be >= 1, got {opt.min_visible}")
    _check_encoder_options(opt)
    if opt.missing not in MISSING:
        raise ValueError(f"missing must be one of {MISSING}, got {opt.missing!r}")
    if not opt.conditional_bandwidth > 0 or opt.conditional_hidden_bandwidth < 0 or opt.conditional_neighbours < 0:
        raise ValueError("conditional_bandwidth must be > 0, conditional_hidden_bandwidth and conditional_neighbours "
                         f">= 0; got {opt.conditional_bandwidth}, {opt.conditional_hidden_bandwidth}, "
                         f"{opt.conditional_neighbours}")
    if opt.conditional_weights not in ("latents", "features"):
        raise ValueError(f"conditional_weights must be 'latents' or 'features', got {opt.conditional_weights!r}")
    _check_switches(opt)
    _check_option_numbers(opt)


def _check_switches(opt: FitOptions) -> None:
    """The on/off options are booleans, and an option that only another one switches on has it."""
    for name in ("adaptive_axes", "sequence", "dynamics", "estimate_shape", "scale_latents", "conditional_adaptive"):
        if not isinstance(getattr(opt, name), (bool, np.bool_)):  # "False" is truthy: it ran as True
            raise ValueError(f"fit option {name} must be True or False, got {getattr(opt, name)!r}")
    if opt.conditional_adaptive and not opt.conditional_neighbours:
        raise ValueError("fit option conditional_adaptive needs conditional_neighbours K > 0 (the K-th nearest "
                         "particle sets each row's width); it was dropped silently")
    if isinstance(opt.smoothness, (int, float)) and opt.smoothness > 0 and not opt.sequence:
        raise ValueError(f"fit option smoothness ({opt.smoothness}) smooths the clip's latents over time: it needs "
                         "sequence=True (it was ignored per frame)")


def _check_option_numbers(opt: FitOptions) -> None:
    """Counts are integers in range, and every number is finite (NaN passes ``x < 0`` checks)."""
    for name, low in (("starts", 1), ("candidates", 1), ("hypotheses", 1), ("history", 1), ("chunk", 1),
                      ("min_visible", 1), ("prune_iter", 0), ("coarse_iter", 0), ("fine_iter", 0),
                      ("smooth_iter", 0), ("shape_rounds", 0), ("encoder_starts", 0), ("adaptive_iter", 0),
                      ("adaptive_axes_iter", 0), ("input_median", 0),
                      ("point_refine", 0), ("conditional_neighbours", 0)):
        v = getattr(opt, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"fit option {name} must be an integer >= {low}, got {v!r}")
    if opt.input_median > 1 and opt.input_median % 2 == 0:
        raise ValueError(f"fit option input_median must be 0, 1 or an odd number of frames, got {opt.input_median}")
    sig = np.asarray(opt.sigma, dtype=np.float64) if not isinstance(opt.sigma, str) else np.array(np.nan)
    if sig.shape not in ((), (1,), (3,)) or not (np.isfinite(sig).all() and (sig > 0).all()):
        raise ValueError(f"fit option sigma must be a positive finite number (or three), got {opt.sigma!r}")
    for name, low, strict in (("loss_scale", 0, True), ("prior_weight", 0, False), ("smoothness", 0, False),
                              ("temperature", 0, True), ("variance_floor", 0, False), ("tol", 0, False),
                              ("residual", 0, True), ("w2_scale", 0, False), ("adaptive_sigma", 0, False),
                              ("temporal_filter", 0, False), ("completion", 0, False)):
        v = getattr(opt, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v) or (
                v <= low if strict else v < low):
            raise ValueError(f"fit option {name} must be a finite number {'>' if strict else '>='} {low}, got {v!r}")


def resolve_options(options: FitOptions | None, overrides: dict[str, Any]) -> FitOptions:
    """``options`` (default ``FitOptions()``) with the ``overrides`` fields replaced, every value checked."""
    opt = options or FitOptions()
    if overrides:
        unknown = set(overrides) - set(FitOptions.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown fit options {sorted(unknown)}; see FitOptions")
        opt = replace(opt, **overrides)
    _check_options(opt)
    return opt
