"""A fit's answer filtered over time: a Gaussian kernel over the consecutive frames of a clip.

The per-frame fits of a clip (the encoder's above all: one network pass per frame) are independent draws
around the true motion: the keypoints' noise moves each one a little, in no consistent direction from frame
to frame. Averaging each frame with its neighbours, weighted by a Gaussian of the frame distance, removes much
of that jitter at almost no cost (bench/RESULTS.md, "estimators: the dog encoder", session 11).
:func:`filter_over_time` is the masked kernel (frames without a fit, e.g. flagged ones, do not count) and
:func:`project_rotations` brings averaged rotation matrices back onto SO(3) (the chordal mean), so that the
filtered answer is again a valid pose of the skeleton. Used by :func:`estimators.fitting.fit_to_joints` with
``FitOptions.temporal_filter`` > 0 (its standard deviation, in frames).
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["filter_over_time", "project_rotations", "median_over_time", "TRUNCATE", "DEFAULT_SIGMA",
           "FOOTAGE_OPTIONS"]

#: The kernel is cut at this many standard deviations.
TRUNCATE = 4.0
#: The standard deviation (frames at 30 fps) of the sequence protocol's filtered encoder methods
#: (``encoder_filter``, ``window_encoder_filter``), chosen on the held-out windows of 8 training clips
#: (bench/RESULTS.md, "estimators: the dog encoder", session 11).
DEFAULT_SIGMA = 1.5
#: The fast path for footage (the sequence protocol's ``encoder_points``; ``hgplvm fit --options``): a running
#: median of 3 frames over the input, the completion network's points for the missing ones, the encoder, a filter
#: of 1 frame (session 11: 21.3 / 20.9 / 28.1 mm on the held-out windows of 8 training clips against 22.2 / 21.8 /
#: 28.9 without the median at 1.5 frames; the method ``encoder_complete_filter``), then the pose moved onto the
#: points network's filtered targets by a Gauss-Newton step (``point_refine``, :mod:`estimators.point_refine`;
#: session 12: 17.5 / 16.9 / 26.5 on the same windows, 17.4 / 16.8 / 26.5 with 2 steps at ~25 % fewer frames/s,
#: beside the whole-clip fit's 18.3 / 17.7 / 27.7).
FOOTAGE_OPTIONS = {"input_median": 3, "completion": 1.0, "temporal_filter": 1.0, "point_refine": 1}


def filter_over_time(values: torch.Tensor, frames: torch.Tensor, num_frames: int, sigma: float) -> torch.Tensor:
    """``values`` (B, ...) of the frames ``frames`` (B,) (distinct, increasing indices in ``[0, num_frames)``)
    averaged with a Gaussian kernel of ``sigma`` frames over the frames present: each output row is
    ``sum_j k(t_i - t_j) v_j / sum_j k(t_i - t_j)`` over the given frames ``j`` within ``TRUNCATE * sigma``.
    ``sigma`` 0 returns ``values``."""
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be a finite number >= 0, got {sigma!r}")
    B = values.shape[0]
    if frames.shape != (B,):
        raise ValueError(f"frames must be ({B},), got {tuple(frames.shape)}")
    if sigma == 0 or B < 2:
        return values
    half = max(1, int(math.ceil(TRUNCATE * sigma)))
    k = torch.exp(-0.5 * (torch.arange(-half, half + 1, dtype=values.dtype) / sigma) ** 2)
    flat = values.reshape(B, -1)
    full = values.new_zeros(num_frames, flat.shape[1] + 1)
    full[frames, :-1] = flat
    full[frames, -1] = 1.0  # the mask: the denominator
    out = torch.nn.functional.conv1d(full.T[:, None], k.flip(0)[None, None], padding=half)[:, 0].T
    out = out[frames]
    return (out[:, :-1] / out[:, -1:]).reshape(values.shape)


def project_rotations(M: torch.Tensor) -> torch.Tensor:
    """The nearest rotations (..., 3, 3) to the matrices ``M`` (Frobenius norm: ``U V^T`` of the SVD with the
    sign of the last singular direction fixed so that the determinant is +1)."""
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(*M.shape[:-2], 3, dtype=M.dtype)
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vh


def median_over_time(X: np.ndarray, window: int) -> np.ndarray:
    """Each point of a clip's joints ``X`` (T, P, 3; NaN = missing) replaced by the running median, per
    coordinate, of ``window`` (odd) of the frames where that point is seen (missing points stay missing): a
    single-frame outlier of the keypoint network is dropped, a steady motion kept. ``window`` 0 or 1 returns
    ``X``."""
    from scipy.ndimage import median_filter

    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0 or (window > 1 and window % 2 == 0):
        raise ValueError(f"window must be 0, 1 or an odd number of frames, got {window!r}")
    if window <= 1:
        return X
    out = np.array(X, dtype=np.float64)
    for p in range(out.shape[1]):
        seen = np.flatnonzero(np.isfinite(out[:, p]).all(-1))
        if seen.size > 1:
            out[seen, p] = median_filter(out[seen, p], size=(int(window), 1), mode="nearest")
    return out
