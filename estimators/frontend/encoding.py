"""Between camera space and the network's 256 x 256 world: the input image and J_3D256.

``encode_image`` crops an RGBD image by :func:`~estimators.frontend.crop.crop_rgbd` and lays it out
as the network's input; ``encode_joints`` maps camera-space joints to J_3D256 (crop pixels and the
normalised depth) and ``decode_joints`` maps J_3D256 back, exactly inverting ``encode_joints``.

Input layout (not stated in the paper): channels-first float32 ``(4, 256, 256)``: the masked colour
in [0, 1] and the depth divided by the depth normalisation's ``max_root_depth`` (8 m), so that a
foreground pixel's depth channel reads in the units of the root's normalised depth / 255;
background pixels are 0 in every channel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import PinholeCamera
from .crop import CROP_SIZE, PADDED_SIZE, CropTransform, crop_rgbd
from .depth import DepthNormalisation

__all__ = ["EncodedImage", "EncodedJoints", "encode_image", "encode_joints", "decode_joints"]


@dataclass(frozen=True)
class EncodedImage:
    """Network input of a batch.

    Attributes
    ----------
    input : float32 array (B, 4, size, size)
        Colour and scaled depth, channels first.
    mask : bool array (B, size, size)
        The cropped mask.
    transform : CropTransform
        Batched crop transform (full image -> crop).
    """

    input: np.ndarray
    mask: np.ndarray
    transform: CropTransform


@dataclass(frozen=True)
class EncodedJoints:
    """Joints in J_3D256 (or back in camera space) with the range flags of the depth (de)normalisation.

    Attributes
    ----------
    joints : float64 array (B, J, 3)
    clipped : bool array (B, J)
        Joints whose depth fell outside the normalisation's range and was clipped.
    """

    joints: np.ndarray
    clipped: np.ndarray


def _batched(a: np.ndarray, ndim: int) -> tuple[np.ndarray, bool]:
    a = np.asarray(a)
    if a.ndim == ndim - 1:
        return a[None], True
    return a, False


def encode_image(
    rgbd: np.ndarray,
    mask: np.ndarray,
    normalisation: DepthNormalisation | None = None,
    *,
    size: int = CROP_SIZE,
    padded: int = PADDED_SIZE,
) -> EncodedImage:
    """Crop RGBD images ``(B, H, W, 4)`` (or one ``(H, W, 4)``) with masks ``(B, H, W)`` for the network.

    Returns an :class:`EncodedImage` (always batched).
    """
    normalisation = normalisation or DepthNormalisation()
    rgbd, _ = _batched(rgbd, 4)
    mask, _ = _batched(mask, 3)
    if rgbd.shape[-1] != 4:
        raise ValueError(f"encode_image: rgbd must have 4 channels (RGB + depth), got shape {rgbd.shape}")
    cropped = crop_rgbd(rgbd, mask, size=size, padded=padded)
    x = cropped.image.astype(np.float32)
    x[..., 3] /= np.float32(normalisation.max_root_depth)
    x = np.ascontiguousarray(x.transpose(0, 3, 1, 2))
    return EncodedImage(x, cropped.mask, cropped.transform)


def encode_joints(
    joints: np.ndarray,
    transform: CropTransform,
    camera: PinholeCamera,
    normalisation: DepthNormalisation | None = None,
) -> EncodedJoints:
    """Camera-space joints ``(B, J, 3)`` (metres) to J_3D256 under batched crop transforms.

    x, y: the joints' pixels in the full image (J_2Dfull) through the crop (J_2D256); z: the
    camera-space depth through the depth normalisation (clipped and flagged outside its range).
    """
    normalisation = normalisation or DepthNormalisation()
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[-1] != 3 or joints.shape[:1] != transform.batch_shape:
        raise ValueError(
            f"encode_joints: joints must have shape {transform.batch_shape + ('J', 3)}, got {joints.shape}"
        )
    uv = transform.forward(camera.project(joints))
    z = normalisation.normalise(joints[..., 2])
    return EncodedJoints(np.concatenate([uv, z.values[..., None]], axis=-1), z.clipped)


def decode_joints(
    joints_256: np.ndarray,
    transform: CropTransform,
    camera: PinholeCamera,
    normalisation: DepthNormalisation | None = None,
) -> EncodedJoints:
    """J_3D256 ``(B, J, 3)`` back to camera-space joints in metres (exact inverse of :func:`encode_joints`).

    Normalised depths outside ``[0, 255]`` are clipped and flagged.
    """
    normalisation = normalisation or DepthNormalisation()
    joints_256 = np.asarray(joints_256, dtype=np.float64)
    if joints_256.ndim != 3 or joints_256.shape[-1] != 3 or joints_256.shape[:1] != transform.batch_shape:
        raise ValueError(
            f"decode_joints: joints must have shape {transform.batch_shape + ('J', 3)}, got {joints_256.shape}"
        )
    z = normalisation.denormalise(joints_256[..., 2])
    uv = transform.inverse(joints_256[..., :2])
    return EncodedJoints(camera.backproject(uv, z.values), z.clipped)
