"""The RGBD-Dog crop ("imCrop") and its exact inverse for points.

The algorithm, step by step as the paper states it:

1. the bounding box of the binary dog mask;
2. apply the mask to the RGBD image (background set to 0);
3. crop the image to the box;
4. make it square by adding rows or columns symmetrically (an odd difference puts the extra row or
   column at the bottom or right);
5. scale to ``size`` x ``size`` (256);
6. pad to ``padded`` x ``padded`` (293), symmetrically again (18 before, 19 after);
7. rescale to ``size`` x ``size``.

Points follow the same steps. Pixel coordinates use the pixel-index convention of
:mod:`estimators.frontend.camera` (centre of pixel i at i); a resize by a factor f maps the continuous
coordinate ``u + 0.5`` to ``f (u + 0.5)``. The whole chain is then one affine map per image,
``p_256 = scale * p_full + offset``, with the same scale on both axes, so its inverse is exact to
float precision.

Resampling choices (not stated in the paper): every channel is resampled by normalised convolution
(bilinear, antialiased when shrinking) of ``channel * mask`` divided by the resampled mask, and a
pixel of the result belongs to the mask when the resampled mask is at least 0.5. Depth on the
silhouette's edge is therefore an average of the dog's own depths, never a blend with the
background's 0. The threshold (``mask_threshold``, 0.25 by default rather than 0.5) keeps
structures of one pixel, such as a thin leg in a large box, from vanishing when the crop shrinks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["CropTransform", "CroppedRGBD", "crop_transform", "crop_rgbd", "CROP_SIZE", "PADDED_SIZE"]

CROP_SIZE = 256
PADDED_SIZE = 293


def _as_mask(mask: np.ndarray, where: str) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.dtype != np.bool_:
        if not np.isin(mask, (0, 1)).all():
            raise ValueError(f"{where}: mask must be boolean or 0/1 valued")
        mask = mask.astype(bool)
    return mask


@dataclass(frozen=True)
class CropTransform:
    """The crop of one image or of a batch, as integer box data; batch shape ``B`` is ``()`` or ``(N,)``.

    Attributes
    ----------
    box : int array ``(*B, 4)``
        Inclusive mask box ``(row0, row1, col0, col1)`` in the full image.
    side : int array ``(*B,)``
        Side of the square made from the box, ``max(rows, cols)``.
    pad : int array ``(*B, 2)``
        Rows added on top and columns added on the left to make the square.
    image_size : (int, int)
        ``(height, width)`` of the full image.
    size, padded : int
        Output side (256) and padded side (293).
    """

    box: np.ndarray
    side: np.ndarray
    pad: np.ndarray
    image_size: tuple[int, int]
    size: int = CROP_SIZE
    padded: int = PADDED_SIZE

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.side))

    @property
    def pad_before(self) -> int:
        """Rows/columns added before the image in the ``size -> padded`` step."""
        return (self.padded - self.size) // 2

    @property
    def scale(self) -> np.ndarray:
        """Pixels of the output per pixel of the full image, shape ``(*B,)``."""
        return (self.size / np.asarray(self.side, dtype=np.float64)) * (self.size / self.padded)

    @property
    def offset(self) -> np.ndarray:
        """Offset ``(u, v)`` of the affine map in output pixels, shape ``(*B, 2)``."""
        box = np.asarray(self.box, dtype=np.float64)
        pad = np.asarray(self.pad, dtype=np.float64)
        side = np.asarray(self.side, dtype=np.float64)
        # continuous coordinate of the full image's origin after crop and square padding
        origin = np.stack([pad[..., 1] - box[..., 2], pad[..., 0] - box[..., 0]], axis=-1) + 0.5
        f1 = (self.size / side)[..., None]
        f2 = self.size / self.padded
        return (origin * f1 + self.pad_before) * f2 - 0.5

    def _check_points(self, points: np.ndarray, where: str) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)
        b = self.batch_shape
        if points.ndim != len(b) + 2 or points.shape[: len(b)] != b or points.shape[-1] != 2:
            raise ValueError(f"CropTransform.{where}: points must have shape {b + ('N', 2)}, got {points.shape}")
        return points

    def _broadcast(self) -> tuple[np.ndarray, np.ndarray]:
        b = self.batch_shape
        return self.scale.reshape(b + (1, 1)), self.offset.reshape(b + (1, 2))

    def forward(self, points: np.ndarray) -> np.ndarray:
        """Full-image pixels ``(*B, N, 2)`` (J_2Dfull) to output pixels (J_2D256), ``(*B, N, 2)``."""
        points = self._check_points(points, "forward")
        scale, offset = self._broadcast()
        return points * scale + offset

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """Output pixels ``(*B, N, 2)`` back to full-image pixels; exact inverse of :meth:`forward`."""
        points = self._check_points(points, "inverse")
        scale, offset = self._broadcast()
        return (points - offset) / scale

    def __getitem__(self, index: int) -> CropTransform:
        if self.batch_shape == ():
            raise IndexError("CropTransform: an unbatched transform cannot be indexed")
        return CropTransform(
            box=np.asarray(self.box)[index],
            side=np.asarray(self.side)[index],
            pad=np.asarray(self.pad)[index],
            image_size=self.image_size,
            size=self.size,
            padded=self.padded,
        )

    def __len__(self) -> int:
        if self.batch_shape == ():
            raise TypeError("CropTransform: an unbatched transform has no length")
        return self.batch_shape[0]

    @staticmethod
    def stack(transforms: list[CropTransform]) -> CropTransform:
        """Stack unbatched transforms of the same image size into a batched one."""
        if not transforms:
            raise ValueError("CropTransform.stack: no transforms given")
        first = transforms[0]
        for t in transforms:
            if (t.image_size, t.size, t.padded, t.batch_shape) != (first.image_size, first.size, first.padded, ()):
                raise ValueError("CropTransform.stack: transforms must be unbatched with equal sizes")
        return CropTransform(
            box=np.stack([t.box for t in transforms]),
            side=np.stack([t.side for t in transforms]),
            pad=np.stack([t.pad for t in transforms]),
            image_size=first.image_size,
            size=first.size,
            padded=first.padded,
        )


def _single_transform(mask: np.ndarray, where: str, size: int, padded: int) -> CropTransform:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise ValueError(f"{where}: the mask is empty, there is no dog to crop")
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
    h, w = r1 - r0 + 1, c1 - c0 + 1
    side = max(h, w)
    return CropTransform(
        box=np.array([r0, r1, c0, c1]),
        side=np.array(side),
        pad=np.array([(side - h) // 2, (side - w) // 2]),
        image_size=(int(mask.shape[0]), int(mask.shape[1])),
        size=size,
        padded=padded,
    )


def crop_transform(mask: np.ndarray, *, size: int = CROP_SIZE, padded: int = PADDED_SIZE) -> CropTransform:
    """The crop transform of a mask ``(H, W)`` or of a batch of masks ``(B, H, W)``, without the image.

    Raises
    ------
    ValueError
        If a mask is empty (naming its index in the batch) or not boolean/0-1 valued.
    """
    if padded < size or size < 1:
        raise ValueError(f"crop_transform: need 1 <= size <= padded, got size={size}, padded={padded}")
    mask = _as_mask(mask, "crop_transform")
    if mask.ndim == 2:
        return _single_transform(mask, "crop_transform", size, padded)
    if mask.ndim != 3:
        raise ValueError(f"crop_transform: mask must have shape (H, W) or (B, H, W), got {mask.shape}")
    return CropTransform.stack(
        [_single_transform(m, f"crop_transform (image {i})", size, padded) for i, m in enumerate(mask)]
    )


@dataclass(frozen=True)
class CroppedRGBD:
    """Result of :func:`crop_rgbd`.

    Attributes
    ----------
    image : float32 array ``(*B, size, size, C)``
        The masked, cropped and rescaled image (channels as given, background 0).
    mask : bool array ``(*B, size, size)``
        The mask after the same steps.
    transform : CropTransform
        The point transform (full image -> crop) of every image.
    """

    image: np.ndarray
    mask: np.ndarray
    transform: CropTransform


def _resize(num: torch.Tensor, den: torch.Tensor, out: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize ``num (1, C, s, s)`` and ``den (1, 1, s, s)`` to ``out`` x ``out`` (bilinear)."""
    shrink = num.shape[-1] > out
    return (F.interpolate(num, size=(out, out), mode="bilinear", align_corners=False, antialias=shrink),
            F.interpolate(den, size=(out, out), mode="bilinear", align_corners=False, antialias=shrink))


def _crop_single(
    image: np.ndarray, mask: np.ndarray, t: CropTransform, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    r0, r1, c0, c1 = (int(x) for x in t.box)
    side = int(t.side)
    top, left = (int(x) for x in t.pad)
    m = torch.from_numpy(mask[r0 : r1 + 1, c0 : c1 + 1].astype(np.float32))
    x = torch.from_numpy(np.ascontiguousarray(image[r0 : r1 + 1, c0 : c1 + 1], dtype=np.float32))
    # apply the mask, crop (done above), square by symmetric padding
    x = (x * m[..., None]).permute(2, 0, 1)[None]
    m = m[None, None]
    h, w = m.shape[-2:]
    pads = (left, side - w - left, top, side - h - top)
    x, m = F.pad(x, pads), F.pad(m, pads)
    # scale to size, pad to padded, rescale to size
    x, m = _resize(x, m, t.size)
    before = t.pad_before
    after = t.padded - t.size - before
    x, m = F.pad(x, (before, after, before, after)), F.pad(m, (before, after, before, after))
    x, m = _resize(x, m, t.size)
    inside = m >= threshold
    x = torch.where(inside, x / m.clamp_min(1e-6), torch.zeros(()))
    return x[0].permute(1, 2, 0).numpy(), inside[0, 0].numpy()


def crop_rgbd(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    size: int = CROP_SIZE,
    padded: int = PADDED_SIZE,
    mask_threshold: float = 0.25,
) -> CroppedRGBD:
    """Crop an RGBD image (or a batch) to the network's input by the paper's algorithm.

    Parameters
    ----------
    image : array (H, W, C) or (B, H, W, C)
        The image; for RGBD, ``C = 4`` (colour in [0, 1], depth in metres), but any channels work.
    mask : array (H, W) or (B, H, W)
        The dog's binary mask.
    size, padded : int
        Output side (256) and the side of the intermediate padding (293).
    mask_threshold : float
        Resampled mask coverage from which an output pixel belongs to the mask, in (0, 1].

    Returns
    -------
    CroppedRGBD
        Image ``(*B, size, size, C)`` float32, mask ``(*B, size, size)`` and the point transform.

    Raises
    ------
    ValueError
        On an empty mask (naming the image), mismatched shapes or non-finite pixels in the mask.
    """
    image = np.asarray(image)
    mask = _as_mask(mask, "crop_rgbd")
    if image.ndim not in (3, 4) or image.shape[:-1] != mask.shape:
        raise ValueError(
            f"crop_rgbd: image (H, W, C) or (B, H, W, C) must match mask (H, W) or (B, H, W); "
            f"got image {image.shape}, mask {mask.shape}"
        )
    if not 0 < mask_threshold <= 1:
        raise ValueError(f"crop_rgbd: mask_threshold must lie in (0, 1], got {mask_threshold}")
    transform = crop_transform(mask, size=size, padded=padded)
    if image.ndim == 3:
        if not np.isfinite(image[mask]).all():
            raise ValueError("crop_rgbd: the image has non-finite values inside the mask")
        out, out_mask = _crop_single(image, mask, transform, mask_threshold)
        return CroppedRGBD(out, out_mask, transform)
    outs, masks = [], []
    for i in range(image.shape[0]):
        if not np.isfinite(image[i][mask[i]]).all():
            raise ValueError(f"crop_rgbd: image {i} has non-finite values inside the mask")
        o, m = _crop_single(image[i], mask[i], transform[i], mask_threshold)
        outs.append(o)
        masks.append(m)
    return CroppedRGBD(np.stack(outs), np.stack(masks), transform)
