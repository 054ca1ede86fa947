"""The RGBD-Dog depth normalisation ("normalisedDepth") and its exact inverse.

The paper's two assumptions: the root joint (index 0) lies within ``max_root_depth`` (8 m, the
Kinect v2's range) of the camera, and every other joint is an offset from the root within
``+- max_offset`` (2 m, after Sun et al. 2018). The mapping to ``[0, scale]`` (``scale`` = 255) is not
stated in the paper; this module uses the natural affine one::

    root:   n_0 = scale * z_0 / max_root_depth
    other:  n_j = scale * (z_j - z_0 + max_offset) / (2 * max_offset)

Values outside the assumptions are clipped to the range and flagged (a boolean per joint), never
returned silently wrong; the inverse clips and flags network outputs outside ``[0, scale]`` in the
same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DepthNormalisation", "NormalisedDepth"]


@dataclass(frozen=True)
class NormalisedDepth:
    """Values and range flags of a (de)normalisation.

    Attributes
    ----------
    values : float64 array (..., J)
        The mapped values (normalised units or metres), clipped to the range.
    clipped : bool array (..., J)
        True where the input lay outside the range and was clipped.
    """

    values: np.ndarray
    clipped: np.ndarray


@dataclass(frozen=True)
class DepthNormalisation:
    """Depth normalisation of per-joint camera-space z to ``[0, scale]``.

    Parameters
    ----------
    max_root_depth : float
        Largest root depth in metres (8).
    max_offset : float
        Largest absolute depth offset of a joint from the root in metres (2).
    scale : float
        Upper end of the normalised range (255).
    root : int
        Index of the root joint (0).
    """

    max_root_depth: float = 8.0
    max_offset: float = 2.0
    scale: float = 255.0
    root: int = 0

    def __post_init__(self) -> None:
        for name in ("max_root_depth", "max_offset", "scale"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"DepthNormalisation.{name} must be positive and finite, got {value}")

    def _check(self, z: np.ndarray, where: str) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim < 1 or z.shape[-1] <= self.root:
            raise ValueError(f"DepthNormalisation.{where}: expected shape (..., J) with J > {self.root}, got {z.shape}")
        if not np.isfinite(z).all():
            bad = np.argwhere(~np.isfinite(z))[0]
            raise ValueError(f"DepthNormalisation.{where}: non-finite value at index {tuple(int(i) for i in bad)}")
        return z

    def normalise(self, z: np.ndarray) -> NormalisedDepth:
        """Camera-space depths ``(..., J)`` in metres to normalised values in ``[0, scale]``."""
        z = self._check(z, "normalise")
        root = z[..., self.root : self.root + 1]
        offsets = z - root
        raw = self.scale * (offsets + self.max_offset) / (2.0 * self.max_offset)
        raw[..., self.root] = self.scale * root[..., 0] / self.max_root_depth
        return self._clip(raw)

    def denormalise(self, n: np.ndarray) -> NormalisedDepth:
        """Normalised values ``(..., J)`` back to camera-space depths in metres (exact inverse).

        Values outside ``[0, scale]`` (a network's output can stray) are clipped first and flagged.
        """
        n = self._check(n, "denormalise")
        clipped = self._clip(n)
        n = clipped.values
        root = n[..., self.root : self.root + 1] / self.scale * self.max_root_depth
        z = root + n / self.scale * (2.0 * self.max_offset) - self.max_offset
        z[..., self.root] = root[..., 0]
        return NormalisedDepth(z, clipped.clipped)

    def _clip(self, raw: np.ndarray) -> NormalisedDepth:
        clipped = (raw < 0.0) | (raw > self.scale)
        return NormalisedDepth(np.clip(raw, 0.0, self.scale), clipped)
