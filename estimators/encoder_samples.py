"""The training samples of the joint encoders (the dog encoder, :mod:`estimators.dog_encoder`): training poses
through the public protocol's simulated network (:func:`estimators.simulate.simulate_network`), canonicalised as a
test frame is, drawn once (:func:`_simulate_samples`) or afresh per batch (:func:`online_samples`), optionally
mirrored left-right (:func:`mirror_points`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .alignment import up_rotation
from .simulate import NoiseModel, point_parts, simulate_network
from .weights import fitting_weights

if TYPE_CHECKING:
    from .dog_encoder import DogEncoder

__all__ = ["online_samples", "exact_points", "mirror_pairs", "mirror_points"]


def _training_points(dm: Any) -> torch.Tensor:
    """The model's training poses as points (N, J + E, 3) in the model frame (metres)."""
    from skeleton import forward_kinematics

    F = dm.training_features().to(torch.float64)
    sk = dm.skeleton
    R, root = dm.layout.from_features(F)
    return forward_kinematics(sk, R, root, offsets=torch.tensor(np.array(sk.offsets), dtype=torch.float64),
                              include_end_sites=True,
                              end_site_offsets=torch.tensor(np.array(sk.end_site_offsets), dtype=torch.float64))


def _simulate_samples(dm: Any, pts: np.ndarray, draws: int, noise: NoiseModel, rng: np.random.Generator,
                      group: int = 8, drop_sites: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``draws`` simulated network outputs of every training pose: joints (M, P, 3) with NaN, weights
    (M, P), the index of each pose (M,) and the true joints (M, P, 3) in the same camera frame. Frames go through the simulator in random groups of
    ``group`` (one rigid transform per group); ``drop_sites`` of the samples lose their end sites."""
    sk = dm.skeleton
    pp = point_parts(dm.layout.parts, sk.names, sk.end_site_parents)
    N = pts.shape[0]
    Xs, Cs, idx, Gs = [], [], [], []
    for _ in range(draws):
        order = rng.permutation(N)
        for s in range(0, N, group):
            sel = order[s:s + group]
            sim = simulate_network(pts[sel], pp, noise, seed=rng)
            X = sim.joints.copy()
            C = sim.confidence.copy()
            drop = rng.random(len(sel)) < drop_sites
            X[drop, sk.num_joints:] = np.nan
            C[drop, sk.num_joints:] = 0.0
            Xs.append(X)
            Gs.append(sim.truth)
            Cs.append(C)
            idx.append(sel)
    X = np.concatenate(Xs)
    return X, fitting_weights(X, sk, np.concatenate(Cs)), np.concatenate(idx), np.concatenate(Gs)  # row-wise


def exact_points(noise: NoiseModel) -> NoiseModel:
    """``noise`` without the measurement noise and the outliers (the rigid transform and the occlusion kept):
    the points a perfect detector gives where it sees."""
    return replace(noise, sigma_xy=0.0, sigma_z=0.0, outlier_rate=0.0)


def online_samples(dm: Any, enc: DogEncoder, poses: np.ndarray, noise: NoiseModel | str, rng: np.random.Generator,
                   mirror: np.ndarray | None = None, clean_fraction: float = 0.0
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One fresh batch of stage-2 samples: poses (B, P, 3) (world, metres) through the simulated network
    (one draw each, as :func:`train_dog_encoder`'s pre-drawn samples) and canonicalised. With ``mirror`` (the
    permutation of :func:`mirror_pairs`) a random half is mirrored first (:func:`mirror_points`). A random
    ``clean_fraction`` of the poses go through :func:`exact_points` of ``noise`` instead (the batch's first
    rows). Returns the encoder's values (B, 3P) and mask (B, 3P) (float32, bool) and the true joints in the
    canonical frame (B, P, 3)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (enc.num_points, 3):
        raise ValueError(f"poses must be (B, {enc.num_points}, 3), got {poses.shape}")
    if mirror is not None:
        flip = rng.random(poses.shape[0]) < 0.5
        poses = poses.copy()
        poses[flip] = mirror_points(poses[flip], mirror)
    model = _noise_model(noise)
    if not 0.0 <= clean_fraction <= 1.0:
        raise ValueError(f"clean_fraction must be in [0, 1], got {clean_fraction!r}")
    k = int(rng.binomial(poses.shape[0], clean_fraction)) if clean_fraction > 0 else 0
    parts = [_simulate_samples(dm, poses[:k], 1, exact_points(model), rng)] if k else []
    if k < poses.shape[0]:
        parts.append(_simulate_samples(dm, poses[k:], 1, model, rng))
    X, W, G = (np.concatenate([p[i] for p in parts]) for i in (0, 1, 3))
    return _canonical_samples(enc, X, W, G, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))


def mirror_pairs(names: Sequence[str], end_site_parents: Sequence[int] | np.ndarray) -> np.ndarray:
    """The left-right permutation (P,) of the points (joints, then end sites): each ``Left*`` joint and its
    ``Right*`` namesake swap, an end site goes with its parent's mirror; the others stay. ValueError if a
    side's joint has no namesake."""
    names = list(names)
    perm = []
    for n in names:
        other = n.replace("Left", "Right", 1) if n.startswith("Left") else (
            n.replace("Right", "Left", 1) if n.startswith("Right") else n)
        if other not in names:
            raise ValueError(f"mirror: joint {n!r} has no mirror joint {other!r}")
        perm.append(names.index(other))
    esp = [int(j) for j in end_site_parents]
    for j in esp:
        mj = perm[j]
        if mj not in esp:
            raise ValueError(f"mirror: the end site of {names[j]!r} has no mirror on {names[mj]!r}")
        perm.append(len(names) + esp.index(mj))
    return np.asarray(perm, dtype=np.int64)


def mirror_points(points: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """Poses (B, P, 3) (world, Y up) mirrored in the vertical plane x = 0 with left and right points swapped
    (``perm`` from :func:`mirror_pairs`): a mirrored dog of the same bone lengths (a symmetric skeleton)."""
    out = np.asarray(points, dtype=np.float64)[:, perm].copy()
    out[..., 0] *= -1.0
    return out


def _noise_model(noise: NoiseModel | str) -> NoiseModel:
    """``EncoderTrainOptions.noise`` as a :class:`~estimators.simulate.NoiseModel` (a preset's name or one)."""
    if isinstance(noise, str):
        from .simulate import NOISE_PRESETS

        if noise not in NOISE_PRESETS:
            raise ValueError(f"unknown noise setting {noise!r}; choose from {list(NOISE_PRESETS)}")
        return NOISE_PRESETS[noise]
    return noise


def _canonical_samples(enc: DogEncoder, X: np.ndarray, W: np.ndarray, G: np.ndarray, u: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The simulated samples canonicalised as the encoder's input: values (S, 3P) and mask (S, 3P), float32,
    and the true joints in the same canonical frame (S, P, 3)."""
    U = up_rotation(u)
    sigma = torch.full((3,), 0.015, dtype=torch.float64)
    canon, truth = [], []
    for s in range(0, X.shape[0], 8192):
        a = torch.as_tensor(np.nan_to_num(X[s:s + 8192]))
        c, R, t = enc.canonicalise(a, torch.as_tensor(W[s:s + 8192]), u, U, sigma)
        canon.append(c)
        truth.append((torch.as_tensor(G[s:s + 8192]) - t[:, None]) @ R)
    Xc = torch.cat(canon).reshape(X.shape[0], -1).float()
    vis = torch.as_tensor(W > 0)
    Mc = vis[..., None].expand(-1, -1, 3).reshape(X.shape[0], -1)
    return Xc, Mc, torch.cat(truth).float()
