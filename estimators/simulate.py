"""Simulated keypoint-network output (docs/evaluation.md), seeded.

From the ground-truth joints of a clip, in this order:

1. an unknown rigid transform for the whole clip: a random rotation about the vertical axis (uniform
   angle) and a random translation of up to ``max_translation`` (uniform direction, uniform length);
2. noise per joint and frame: ``sigma_xy`` on camera x and y, ``sigma_z`` on z (Gaussian, or Student-t
   with ``noise_df`` degrees of freedom scaled to the same sigma, for heavier tails);
3. outliers: each joint of each frame with probability ``outlier_rate`` is displaced by a random vector
   (uniform direction) of length uniform in ``[outlier_min, outlier_max]``;
4. occlusion: each frame with probability ``occlusion_rate`` loses ``occluded_count`` of the
   ``occlusion_groups`` (chosen at random; default one of the four legs): those joints become NaN with
   confidence 0.

Named settings in :data:`NOISE_PRESETS`: ``default`` (the protocol), ``clean`` (rigid transform only),
``heavy_tails``, ``two_limbs``, ``tail_and_head``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from skeleton.dogs import LEGS

__all__ = ["NoiseModel", "SimulatedJoints", "NOISE_PRESETS", "simulate_network", "LEGS", "point_parts", "with_overrides"]



@dataclass(frozen=True)
class NoiseModel:
    """Parameters of the simulated network (metres, probabilities); see the module docstring."""

    rotate: bool = True
    max_translation: float = 2.0
    sigma_xy: float = 0.020
    sigma_z: float = 0.040
    noise_df: float | None = None
    outlier_rate: float = 0.05
    outlier_min: float = 0.100
    outlier_max: float = 0.300
    occlusion_rate: float = 0.30
    occlusion_groups: tuple[tuple[str, ...], ...] = tuple((leg,) for leg in LEGS)
    occluded_count: int = 1

    def __post_init__(self) -> None:
        for name in ("max_translation", "sigma_xy", "sigma_z", "outlier_min", "outlier_max"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite non-negative number, got {v}")
        for name in ("outlier_rate", "occlusion_rate"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        if self.outlier_max < self.outlier_min:
            raise ValueError("outlier_max must be >= outlier_min")
        if self.noise_df is not None and not self.noise_df > 2:
            raise ValueError(f"noise_df must be > 2 (finite variance), got {self.noise_df}")
        if self.occluded_count < 0 or (self.occlusion_rate > 0 and self.occluded_count > len(self.occlusion_groups)):
            raise ValueError(f"occluded_count must be in [0, {len(self.occlusion_groups)}], got {self.occluded_count}")

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["occlusion_groups"] = [list(g) for g in self.occlusion_groups]
        return d


#: Named settings of the harness.
NOISE_PRESETS: dict[str, NoiseModel] = {
    "default": NoiseModel(),
    "clean": NoiseModel(sigma_xy=0.0, sigma_z=0.0, outlier_rate=0.0, occlusion_rate=0.0),
    "heavy_tails": NoiseModel(noise_df=3.0, outlier_rate=0.10),
    "two_limbs": NoiseModel(occluded_count=2),
    "tail_and_head": NoiseModel(occlusion_groups=(("tail", "head"),), occluded_count=1),
}


@dataclass(frozen=True, eq=False)
class SimulatedJoints:
    """One clip's simulated network output.

    Attributes
    ----------
    joints : (T, P, 3)
        Camera-space joints with noise, outliers and NaN for occluded joints.
    confidence : (T, P)
        1 for visible joints, 0 for occluded ones.
    truth : (T, P, 3)
        The ground truth in the same camera space (rigid transform applied, no noise).
    occluded, outlier : (T, P) bool
    rotation : (3, 3), translation : (3,)
        The clip's rigid transform (world -> camera).
    """

    joints: np.ndarray
    confidence: np.ndarray
    truth: np.ndarray
    occluded: np.ndarray
    outlier: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


def point_parts(parts: Mapping[str, Sequence[str]], names: Sequence[str],
                end_site_parents: Sequence[int] | np.ndarray = ()) -> np.ndarray:
    """``(P,)`` part name of every point: joints by the partition, end sites by their parent joint."""
    owner = {n: p for p, js in parts.items() for n in js}
    out = [owner.get(n, "") for n in names]
    out += [out[int(j)] for j in end_site_parents]
    return np.array(out, dtype=object)


def simulate_network(truth: Any, parts_of_points: Sequence[str] | np.ndarray, noise: NoiseModel | str = "default",
                     seed: int | np.random.Generator | None = 0) -> SimulatedJoints:
    """Simulate the network's output for one clip of ground-truth joints ``(T, P, 3)`` (world, metres).

    Parameters
    ----------
    truth
        ``(T, P, 3)`` world joints (Y up).
    parts_of_points
        ``(P,)`` the part of every point (see :func:`point_parts`): occlusion removes whole parts.
    noise
        A :class:`NoiseModel` or the name of one of :data:`NOISE_PRESETS`.
    seed
        Seed or generator.
    """
    if isinstance(noise, str):
        if noise not in NOISE_PRESETS:
            raise ValueError(f"unknown noise setting {noise!r}; choose from {list(NOISE_PRESETS)}")
        noise = NOISE_PRESETS[noise]
    G = np.asarray(truth, dtype=np.float64)
    if G.ndim != 3 or G.shape[-1] != 3 or not np.isfinite(G).all():
        raise ValueError(f"truth must be finite (T, P, 3), got shape {G.shape}")
    T, P, _ = G.shape
    pp = np.asarray(parts_of_points, dtype=object)
    if pp.shape != (P,):
        raise ValueError(f"parts_of_points must have {P} entries, got {pp.shape}")
    rng = np.random.default_rng(seed)
    # 1. rigid transform about the vertical
    a = rng.uniform(-np.pi, np.pi) if noise.rotate else 0.0
    c, s = np.cos(a), np.sin(a)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    d = rng.normal(size=3)
    d /= max(float(np.linalg.norm(d)), 1e-12)
    t = d * rng.uniform(0.0, noise.max_translation)
    cam = G @ R.T + t
    # 2. noise
    sig = np.array([noise.sigma_xy, noise.sigma_xy, noise.sigma_z])
    if noise.noise_df is None:
        e = rng.normal(size=(T, P, 3))
    else:
        df = noise.noise_df
        e = rng.standard_t(df, size=(T, P, 3)) / np.sqrt(df / (df - 2))
    X = cam + e * sig
    # 3. outliers
    outl = rng.random((T, P)) < noise.outlier_rate
    dirs = rng.normal(size=(T, P, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True).clip(1e-12)
    lengths = rng.uniform(noise.outlier_min, noise.outlier_max, size=(T, P))
    X = np.where(outl[..., None], X + dirs * lengths[..., None], X)
    # 4. occlusion
    occ = np.zeros((T, P), dtype=bool)
    frames = rng.random(T) < noise.occlusion_rate
    groups = noise.occlusion_groups
    for f in np.flatnonzero(frames):
        chosen = rng.choice(len(groups), size=noise.occluded_count, replace=False)
        for g in chosen:
            occ[f] |= np.isin(pp, groups[g])
    X[occ] = np.nan
    conf = np.where(occ, 0.0, 1.0)
    return SimulatedJoints(X, conf, cam, occ, outl & ~occ, R, t,
                           {"yaw": float(a), "noise": noise.to_dict()})


def with_overrides(noise: NoiseModel, **kw: Any) -> NoiseModel:
    """A copy of ``noise`` with fields replaced (validated)."""
    return replace(noise, **kw)


def __getattr__(name: str) -> Any:
    if name == "SETTINGS":
        import warnings

        warnings.warn("estimators.simulate.SETTINGS is deprecated: use NOISE_PRESETS", DeprecationWarning, stacklevel=2)
        return NOISE_PRESETS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
