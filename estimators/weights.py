"""Per-joint fitting weights ``W = W1 * W2 * confidence`` (RGBD-Dog, see docs/skeletons.md).

- ``W1`` ``(P,)``: by joint, the dog definitions (:func:`skeleton.dogs.mann_w1`,
  :func:`skeleton.dogs.rgbd_dog_w1`; end sites weigh 1), ones for other skeletons.
- ``W2`` ``(T, P)``: per frame, from the deviation of each bone's length in the input joints ``L_N`` from
  the skeleton's ``L``: ``dev = |L - L_N| / L``. A bone's weight goes to its child joint (the root keeps 1).

  ``rule="literal"`` (default) is the paper's text read literally: "the inverse of this deviation,
  capped to be within the range [0, 1]", ``W2 = min(1, 1 / dev)``: a bone within 100 % of its length
  keeps weight 1 and only grossly wrong bones lose weight. Other rules: ``"linear"``
  ``max(0, 1 - dev)``; ``"gaussian"`` ``exp(-dev^2 / (2 s^2))`` with ``s = scale``; ``"none"``
  (all ones); or any callable ``dev (ndarray) -> weight``.

  Bones that cannot be measured keep weight 1: zero-length bones of the skeleton (MANN's ``Spine`` sits
  on the hips), and bones with a missing end (NaN joint; its own weight is zeroed by the confidence).
- ``confidence`` ``(T, P)``: the keypoint network's own; 0 for a missing joint.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from skeleton import Skeleton

__all__ = ["W2_RULES", "joint_weights", "bone_weights", "fitting_weights"]

W2_RULES = ("literal", "linear", "gaussian", "none")


def _points_parents(sk: Skeleton, P: int) -> np.ndarray:
    J, E = sk.num_joints, sk.num_end_sites
    if P not in (J, J + E):
        raise ValueError(f"joints must have {J} points (the skeleton's joints) or {J + E} (with end sites), got {P}")
    parents = np.concatenate([[-1], sk.parents[1:], sk.end_site_parents]).astype(np.int64)
    return parents[:P]


def _reference_lengths(sk: Skeleton, P: int) -> np.ndarray:
    L = np.concatenate([sk.bone_lengths(), sk.end_site_lengths()])
    return L[:P]


def joint_weights(sk: Skeleton, num_points: int) -> np.ndarray:
    """``W1`` ``(P,)`` for ``P`` = joints or joints + end sites of ``sk``."""
    from .dog import w1_for_skeleton

    _points_parents(sk, num_points)
    return w1_for_skeleton(sk, include_end_sites=num_points > sk.num_joints)


def bone_weights(
    joints: Any,
    sk: Skeleton,
    *,
    rule: str | Callable[[np.ndarray], np.ndarray] = "literal",
    scale: float = 0.5,
    lengths: Any = None,
) -> np.ndarray:
    """``W2`` ``(T, P)`` from the bone-length deviation of joints ``(T, P, 3)`` (NaN = missing).

    Parameters
    ----------
    joints
        ``(T, P, 3)`` metres.
    sk
        The skeleton whose bone lengths are the reference (given, or from the shape model).
    rule
        See the module docstring.
    scale
        ``s`` of the ``"gaussian"`` rule.
    lengths
        ``(P,)`` reference bone lengths instead of the skeleton's.
    """
    X = np.asarray(joints, dtype=np.float64)
    if X.ndim != 3 or X.shape[-1] != 3:
        raise ValueError(f"joints must have shape (T, P, 3), got {X.shape}")
    T, P, _ = X.shape
    parents = _points_parents(sk, P)
    L = _reference_lengths(sk, P) if lengths is None else np.asarray(lengths, dtype=np.float64).reshape(-1)
    if L.shape != (P,):
        raise ValueError(f"lengths must have shape ({P},), got {L.shape}")
    W = np.ones((T, P))
    if rule == "none":
        return W
    child = np.flatnonzero((parents >= 0) & (L > 0))
    d = X[:, child] - X[:, parents[child]]
    LN = np.sqrt((d * d).sum(-1))  # (T, C), NaN where an end is missing
    dev = np.abs(L[child] - LN) / L[child]
    if callable(rule):
        w = np.asarray(rule(dev), dtype=np.float64)
    elif rule == "literal":
        with np.errstate(divide="ignore"):
            w = np.minimum(1.0, 1.0 / dev)
    elif rule == "linear":
        w = np.clip(1.0 - dev, 0.0, 1.0)
    elif rule == "gaussian":
        w = np.exp(-0.5 * (dev / scale) ** 2)
    else:
        raise ValueError(f"unknown W2 rule {rule!r}; choose from {W2_RULES} or pass a callable")
    w = np.where(np.isfinite(dev), np.clip(w, 0.0, 1.0), 1.0)
    W[:, child] = w
    return W


def fitting_weights(
    joints: Any,
    sk: Skeleton,
    confidence: Any = None,
    *,
    w1: Any = None,
    rule: str | Callable[[np.ndarray], np.ndarray] = "literal",
    scale: float = 0.5,
) -> np.ndarray:
    """``W = W1 * W2 * confidence`` ``(T, P)``; 0 wherever a joint is missing (NaN)."""
    X = np.asarray(joints, dtype=np.float64)
    T, P = X.shape[:2]
    W1 = joint_weights(sk, P) if w1 is None else np.asarray(w1, dtype=np.float64).reshape(-1)
    if W1.shape != (P,):
        raise ValueError(f"w1 must have shape ({P},), got {W1.shape}")
    W = W1[None, :] * bone_weights(X, sk, rule=rule, scale=scale)
    if confidence is not None:
        W = W * np.asarray(confidence, dtype=np.float64)
    missing = ~np.isfinite(X).all(-1)
    return np.where(missing, 0.0, W)
