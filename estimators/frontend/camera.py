"""Pinhole camera: intrinsics, projection and back-projection.

Conventions: camera space in metres, x right, y down, z forward (the depth); pixel coordinates
``(u, v)`` = (column, row) with the centre of pixel ``(i, j)`` at ``u = i, v = j`` (pixel-index
convention), so that the principal point ``(cx, cy)`` is given in the same units as ``u, v``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PinholeCamera", "KINECT_V2_DEPTH"]


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    The defaults are the typical intrinsics of a Kinect v2 depth camera (512 x 424 pixels,
    about 70.6 x 60 degrees field of view); real devices differ by a few pixels, so pass the
    calibrated values of a device when they are known.

    Parameters
    ----------
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels (pixel-index convention, see the module docstring).
    width, height : int
        Image size in pixels.
    """

    fx: float = 365.456
    fy: float = 365.456
    cx: float = 254.878
    cy: float = 205.395
    width: int = 512
    height: int = 424

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f"PinholeCamera.{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"PinholeCamera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"PinholeCamera.{name} must be a positive integer, got {value}")
            object.__setattr__(self, name, int(value))

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 intrinsic matrix K (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project camera-space points to pixels.

        Parameters
        ----------
        points : array (..., 3)
            Camera-space points in metres; z must be positive.

        Returns
        -------
        array (..., 2)
            Pixel coordinates ``(u, v)``.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-1:] != (3,):
            raise ValueError(f"project: points must have shape (..., 3), got {points.shape}")
        z = points[..., 2]
        finite = np.isfinite(points).all(axis=-1)
        if np.any(finite & (z <= 0)):
            raise ValueError("project: points must lie in front of the camera (z > 0)")
        with np.errstate(invalid="ignore", divide="ignore"):
            u = self.fx * points[..., 0] / z + self.cx
            v = self.fy * points[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1)

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Back-project pixels with their depth (camera-space z) to camera-space points.

        Parameters
        ----------
        pixels : array (..., 2)
            Pixel coordinates ``(u, v)``.
        depth : array (...)
            Camera-space z in metres.

        Returns
        -------
        array (..., 3)
            Camera-space points in metres; exactly inverts :meth:`project` to float precision.
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        if pixels.shape[-1:] != (2,):
            raise ValueError(f"backproject: pixels must have shape (..., 2), got {pixels.shape}")
        if depth.shape != pixels.shape[:-1]:
            raise ValueError(
                f"backproject: depth shape {depth.shape} must equal pixels shape without the last axis {pixels.shape[:-1]}"
            )
        x = (pixels[..., 0] - self.cx) / self.fx * depth
        y = (pixels[..., 1] - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=-1)

    def ray_directions(self) -> np.ndarray:
        """Per-pixel ray directions scaled to unit depth.

        Returns
        -------
        array (height, width, 3)
            ``((u - cx) / fx, (v - cy) / fy, 1)`` for every pixel centre; a point at depth z on the
            ray of a pixel is ``z * d``.
        """
        u = (np.arange(self.width, dtype=np.float64) - self.cx) / self.fx
        v = (np.arange(self.height, dtype=np.float64) - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], axis=-1)

    def contains(self, pixels: np.ndarray) -> np.ndarray:
        """Whether pixel coordinates ``(..., 2)`` lie inside the image (pixel centres 0..size-1)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        return (
            (pixels[..., 0] >= 0)
            & (pixels[..., 0] <= self.width - 1)
            & (pixels[..., 1] >= 0)
            & (pixels[..., 1] <= self.height - 1)
        )

    def to_dict(self) -> dict[str, float | int]:
        """The intrinsics as a plain dict (for JSON)."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }


KINECT_V2_DEPTH = PinholeCamera()
