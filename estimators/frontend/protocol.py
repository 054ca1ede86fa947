"""The keypoint frontend protocol and its adapters.

A frontend turns RGBD images and dog masks into camera-space 3D joints with per-joint confidences:
``predict(rgbd (B, H, W, 4), mask (B, H, W), camera) -> FrontendOutput`` (a single image without the
batch axis works too). Adapters:

- :class:`HourglassFrontend`: the stacked hourglass network (crop, network, integral decoding,
  un-normalise, un-crop, back-project);
- :class:`ConstantFrontend`: one fixed J_3D256 (e.g. the training mean pose) decoded through each
  image's own crop: the baseline a network must beat;
- :class:`PrecomputedFrontend`: joints read from a file, indexed by frame;
- :class:`NoisyOracleFrontend`: the ground truth with the simulated network errors of the evaluation
  protocol (Gaussian noise, outliers, a missing leg), indexed by frame.

Joints a frontend cannot give are NaN with confidence 0.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from skeleton.dogs import LEGS

from .._files import savez_atomic
from .camera import PinholeCamera
from .crop import crop_transform
from .depth import DepthNormalisation
from .encoding import decode_joints, encode_image
from .hourglass import StackedHourglass

__all__ = [
    "Frontend",
    "FrontendOutput",
    "HourglassFrontend",
    "ConstantFrontend",
    "PrecomputedFrontend",
    "NoisyOracleFrontend",
    "mann_limbs",
    "save_joints",
]


@dataclass(frozen=True)
class FrontendOutput:
    """What a frontend predicts.

    Attributes
    ----------
    joints : float64 array (B, J, 3)
        Camera-space joints in metres (x right, y down, z forward); NaN where missing.
    confidence : float64 array (B, J)
        Per-joint confidence in [0, 1]; 0 where missing.
    clipped : bool array (B, J)
        Joints whose depth was clipped to the normalisation's range (their confidence is 0).
    joint_names : tuple of str (J,)
    """

    joints: np.ndarray
    confidence: np.ndarray
    clipped: np.ndarray
    joint_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        j = np.asarray(self.joints, dtype=np.float64)
        c = np.asarray(self.confidence, dtype=np.float64)
        k = np.asarray(self.clipped, dtype=bool)
        if j.ndim != 3 or j.shape[-1] != 3 or c.shape != j.shape[:-1] or k.shape != c.shape:
            raise ValueError(
                f"FrontendOutput: joints (B, J, 3), confidence and clipped (B, J); got {j.shape}, {c.shape}, {k.shape}"
            )
        if self.joint_names and len(self.joint_names) != j.shape[1]:
            raise ValueError(f"FrontendOutput: {len(self.joint_names)} joint names for {j.shape[1]} joints")
        object.__setattr__(self, "joints", j)
        object.__setattr__(self, "confidence", c)
        object.__setattr__(self, "clipped", k)


@runtime_checkable
class Frontend(Protocol):
    """Anything that predicts camera-space joints from RGBD images and masks."""

    joint_names: tuple[str, ...]

    def predict(
        self, rgbd: np.ndarray, mask: np.ndarray, camera: PinholeCamera, *, frames: np.ndarray | None = None
    ) -> FrontendOutput:
        """Joints of images ``rgbd (B, H, W, 4)`` with masks ``(B, H, W)`` seen by ``camera``.

        ``frames`` (B,) names the frames for frontends that look joints up by frame.
        """
        ...


def _batch(rgbd: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rgbd = np.asarray(rgbd)
    mask = np.asarray(mask)
    if rgbd.ndim == 3:
        rgbd, mask = rgbd[None], mask[None]
    if rgbd.ndim != 4 or rgbd.shape[-1] != 4 or mask.shape != rgbd.shape[:-1]:
        raise ValueError(f"predict: rgbd (B, H, W, 4) and mask (B, H, W) expected, got {rgbd.shape}, {mask.shape}")
    return rgbd, mask


def _check_camera(camera: PinholeCamera, rgbd: np.ndarray) -> None:
    if (camera.height, camera.width) != rgbd.shape[1:3]:
        raise ValueError(
            f"predict: the camera's image is {camera.height} x {camera.width}, the images are {rgbd.shape[1]} x {rgbd.shape[2]}"
        )


class HourglassFrontend:
    """The stacked hourglass behind the frontend protocol.

    Parameters
    ----------
    model : StackedHourglass
    joint_names : sequence of str, optional
    normalisation : DepthNormalisation
        Must be the one the network was trained with.
    device : str or torch.device
    batch_size : int
        Images per forward pass.
    """

    def __init__(
        self,
        model: StackedHourglass,
        joint_names: Sequence[str] = (),
        *,
        normalisation: DepthNormalisation | None = None,
        device: str | torch.device = "cpu",
        batch_size: int = 16,
    ) -> None:
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.normalisation = normalisation or DepthNormalisation()
        self.batch_size = int(batch_size)
        self.joint_names = tuple(joint_names)
        if self.joint_names and len(self.joint_names) != model.config.num_joints:
            raise ValueError(
                f"HourglassFrontend: {len(self.joint_names)} names for a network of {model.config.num_joints} joints"
            )

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str | torch.device = "cpu", batch_size: int = 16) -> HourglassFrontend:
        """Load a network saved by the training loop (its joint names and normalisation come along)."""
        from .train import (
            load_checkpoint,  # the checkpoint with its metadata (joint names, normalisation)
        )

        ck = load_checkpoint(path, map_location=device)
        return cls(
            ck.model,
            ck.extra.get("joint_names", ()),
            normalisation=DepthNormalisation(**ck.extra["normalisation"]) if "normalisation" in ck.extra else None,
            device=device,
            batch_size=batch_size,
        )

    def predict_256(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network inputs ``(B, 4, 256, 256)`` to J_3D256 ``(B, J, 3)`` and confidence ``(B, J)``."""
        joints, conf = [], []
        with torch.no_grad():
            for s in range(0, inputs.shape[0], self.batch_size):
                x = torch.from_numpy(np.ascontiguousarray(inputs[s : s + self.batch_size])).to(self.device)
                dec = self.model.decode(self.model(x)[-1])
                joints.append(dec.joints.double().cpu().numpy())
                conf.append(dec.confidence.double().cpu().numpy())
        return np.concatenate(joints), np.concatenate(conf)

    def predict(
        self, rgbd: np.ndarray, mask: np.ndarray, camera: PinholeCamera, *, frames: np.ndarray | None = None
    ) -> FrontendOutput:
        rgbd, mask = _batch(rgbd, mask)
        _check_camera(camera, rgbd)
        enc = encode_image(rgbd, mask, self.normalisation)
        j256, conf = self.predict_256(enc.input)
        dec = decode_joints(j256, enc.transform, camera, self.normalisation)
        conf = np.where(dec.clipped, 0.0, np.clip(conf, 0.0, 1.0))
        return FrontendOutput(dec.joints, conf, dec.clipped, self.joint_names)


class ConstantFrontend:
    """A constant J_3D256 ``(J, 3)`` (e.g. the mean training target) decoded through each image's crop.

    With ``root_offset`` (metres) the root's depth is not the constant's but the image's median
    depth over the mask plus ``root_offset`` (the mean pose placed at the observed distance).
    """

    def __init__(
        self,
        joints_256: np.ndarray,
        joint_names: Sequence[str] = (),
        *,
        normalisation: DepthNormalisation | None = None,
        root_offset: float | None = None,
    ) -> None:
        self.joints_256 = np.asarray(joints_256, dtype=np.float64)
        if self.joints_256.ndim != 2 or self.joints_256.shape[-1] != 3 or not np.isfinite(self.joints_256).all():
            raise ValueError(f"ConstantFrontend: joints_256 must be finite (J, 3), got {self.joints_256.shape}")
        self.joint_names = tuple(joint_names)
        self.normalisation = normalisation or DepthNormalisation()
        self.root_offset = root_offset

    def predict(
        self, rgbd: np.ndarray, mask: np.ndarray, camera: PinholeCamera, *, frames: np.ndarray | None = None
    ) -> FrontendOutput:
        rgbd, mask = _batch(rgbd, mask)
        _check_camera(camera, rgbd)
        transform = crop_transform(mask)
        j256 = np.repeat(self.joints_256[None], rgbd.shape[0], axis=0)
        if self.root_offset is not None:
            n = self.normalisation
            z = np.array([np.median(d[..., 3][m]) for d, m in zip(rgbd, mask, strict=True)]) + self.root_offset
            j256[:, n.root, 2] = n.scale * z / n.max_root_depth
        dec = decode_joints(j256, transform, camera, self.normalisation)
        return FrontendOutput(dec.joints, np.where(dec.clipped, 0.0, 1.0), dec.clipped, self.joint_names)


def _frames(frames: np.ndarray | None, batch: int, total: int, where: str) -> np.ndarray:
    if frames is None:
        if batch != total:
            raise ValueError(f"{where}: pass frames= (which of the {total} stored frames these {batch} images are)")
        return np.arange(total)
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if frames.shape != (batch,):
        raise ValueError(f"{where}: frames must have one entry per image ({batch}), got {frames.shape}")
    if frames.size and (frames.min() < 0 or frames.max() >= total):
        raise ValueError(f"{where}: frames must lie in [0, {total}), got {frames.min()}..{frames.max()}")
    return frames


class PrecomputedFrontend:
    """Joints computed elsewhere, looked up by frame.

    Parameters
    ----------
    joints : array (N, J, 3)
        Camera-space joints in metres; NaN marks a missing joint.
    confidence : array (N, J), optional
        Defaults to 1 for finite joints.
    joint_names : sequence of str
    """

    def __init__(self, joints: np.ndarray, confidence: np.ndarray | None = None, joint_names: Sequence[str] = ()) -> None:
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 3 or joints.shape[-1] != 3:
            raise ValueError(f"PrecomputedFrontend: joints must have shape (N, J, 3), got {joints.shape}")
        missing = ~np.isfinite(joints).all(-1)
        if confidence is None:
            confidence = np.ones(joints.shape[:2])
        confidence = np.asarray(confidence, dtype=np.float64)
        if confidence.shape != joints.shape[:2]:
            raise ValueError(f"PrecomputedFrontend: confidence must have shape {joints.shape[:2]}, got {confidence.shape}")
        if not np.isfinite(confidence).all() or confidence.min(initial=0) < 0 or confidence.max(initial=0) > 1:
            raise ValueError("PrecomputedFrontend: confidence must be finite and within [0, 1]")
        self.joints = np.where(missing[..., None], np.nan, joints)
        self.confidence = np.where(missing, 0.0, confidence)
        self.joint_names = tuple(joint_names)

    @classmethod
    def from_file(cls, path: str | Path) -> PrecomputedFrontend:
        """Read an ``.npz`` with ``joints`` (N, J, 3) metres and optional ``confidence`` (N, J), ``joint_names``."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                if "joints" not in f:
                    raise ValueError(f"PrecomputedFrontend: {path} has no 'joints' array")
                joints = f["joints"]
                conf = f["confidence"] if "confidence" in f else None
                names = tuple(str(n) for n in f["joint_names"]) if "joint_names" in f else ()
        except (OSError, EOFError) as err:
            raise ValueError(f"PrecomputedFrontend: cannot read {path}: {err}") from err
        return cls(joints, conf, names)

    def save(self, path: str | Path) -> None:
        """Write the joints to ``path`` (.npz), through a temporary file renamed into place."""
        save_joints(path, self.joints, self.confidence, self.joint_names)

    def predict(
        self, rgbd: np.ndarray, mask: np.ndarray, camera: PinholeCamera, *, frames: np.ndarray | None = None
    ) -> FrontendOutput:
        rgbd, mask = _batch(rgbd, mask)
        idx = _frames(frames, rgbd.shape[0], self.joints.shape[0], "PrecomputedFrontend.predict")
        return FrontendOutput(self.joints[idx], self.confidence[idx], np.zeros(idx.shape + self.joints.shape[1:2], bool), self.joint_names)


def save_joints(path: str | Path, joints: np.ndarray, confidence: np.ndarray, joint_names: Sequence[str] = (), **extra: np.ndarray) -> None:
    """Write joints ``(N, J, 3)``, confidence ``(N, J)`` and names to an ``.npz`` atomically."""
    savez_atomic(path, {"joints": joints, "confidence": confidence, "joint_names": np.array(joint_names, dtype=str),
                        **extra})


# the legs, front ones first (the order in which the noisy oracle draws occlusions)
_LEGS = (LEGS[1], LEGS[3], LEGS[0], LEGS[2])


def _site_parent(name: str) -> str:
    """The joint an end-site name belongs to (``"LeftHandSite"``, ``"LeftHandSite2"``, ``"LeftHand_end"``)."""
    return re.sub(r"(Site\d*|_end)$", "", name)


def mann_limbs(names: Sequence[str], parts: Sequence[str] = _LEGS) -> dict[str, tuple[int, ...]]:
    """Indices of body parts' points among MANN point ``names`` (joints and ``<joint>Site`` end sites;
    the former ``<joint>_end`` is read too).

    Parts are those of :data:`skeleton.dogs.MANN_PARTS` (the four legs by default); an end site
    belongs to the part of its joint.
    """
    from skeleton.dogs import MANN_PARTS

    names = list(names)
    out = {}
    for part in parts:
        if part not in MANN_PARTS:
            raise ValueError(f"mann_limbs: unknown part {part!r}; known: {sorted(MANN_PARTS)}")
        joints = MANN_PARTS[part]
        out[part] = tuple(i for i, n in enumerate(names) if n in joints or _site_parent(n) in joints)
    empty = [k for k, v in out.items() if not v]
    if empty:
        raise ValueError(f"mann_limbs: no joints of {empty} among the names given")
    return out


@dataclass(frozen=True)
class _Noise:
    sigma_xy: float
    sigma_z: float
    outlier_rate: float
    outlier_range: tuple[float, ...]  # (low, high) metres
    occlusion_rate: float


class NoisyOracleFrontend:
    """Ground-truth camera-space joints with the evaluation protocol's simulated network errors.

    Per joint and frame Gaussian noise (``sigma_xy`` on x and y, ``sigma_z`` on depth, metres), then
    a share ``outlier_rate`` of joints moved by a random direction of length uniform in
    ``outlier_range``, then in a share ``occlusion_rate`` of frames one limb chosen at random is
    missing (NaN, confidence 0). The errors of a frame depend only on ``(seed, frame)``, so a frame
    predicts the same joints whenever it is asked for. The protocol's unknown rigid transform is the
    camera's own pose here (the joints are in camera space).

    Parameters
    ----------
    truth : array (N, J, 3)
        Ground-truth camera-space joints in metres.
    limbs : mapping of limb name -> joint indices
        What an occlusion removes (e.g. :func:`mann_limbs`); empty disables occlusion.
    """

    def __init__(
        self,
        truth: np.ndarray,
        limbs: Mapping[str, Sequence[int]] | None = None,
        joint_names: Sequence[str] = (),
        *,
        sigma_xy: float = 0.02,
        sigma_z: float = 0.04,
        outlier_rate: float = 0.05,
        outlier_range: tuple[float, float] = (0.1, 0.3),
        occlusion_rate: float = 0.3,
        seed: int = 0,
    ) -> None:
        truth = np.asarray(truth, dtype=np.float64)
        if truth.ndim != 3 or truth.shape[-1] != 3 or not np.isfinite(truth).all():
            raise ValueError(f"NoisyOracleFrontend: truth must be finite (N, J, 3), got {truth.shape}")
        if min(sigma_xy, sigma_z) < 0 or not 0 <= outlier_rate <= 1 or not 0 <= occlusion_rate <= 1:
            raise ValueError("NoisyOracleFrontend: sigmas must be >= 0 and rates within [0, 1]")
        if not 0 <= outlier_range[0] <= outlier_range[1]:
            raise ValueError(f"NoisyOracleFrontend: bad outlier_range {outlier_range}")
        self.truth = truth
        self.limbs = {k: tuple(int(i) for i in v) for k, v in (limbs or {}).items()}
        for k, v in self.limbs.items():
            if not v or min(v) < 0 or max(v) >= truth.shape[1]:
                raise ValueError(f"NoisyOracleFrontend: limb {k!r} must index the {truth.shape[1]} joints")
        if occlusion_rate > 0 and not self.limbs:
            raise ValueError("NoisyOracleFrontend: occlusion_rate > 0 needs limbs")
        self.noise = _Noise(sigma_xy, sigma_z, outlier_rate, tuple(outlier_range), occlusion_rate)
        self.seed = int(seed)
        self.joint_names = tuple(joint_names)

    def _frame(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng([self.seed, frame])
        n = self.noise
        j = self.truth.shape[1]
        out = self.truth[frame] + rng.normal(size=(j, 3)) * np.array([n.sigma_xy, n.sigma_xy, n.sigma_z])
        hit = np.asarray(rng.random(j) < n.outlier_rate)
        direction = rng.normal(size=(j, 3))
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        out = out + hit[:, None] * direction * rng.uniform(n.outlier_range[0], n.outlier_range[1], size=(j, 1))
        conf = np.ones(j)
        if self.limbs and rng.random() < n.occlusion_rate:
            names = sorted(self.limbs)
            gone = list(self.limbs[names[rng.integers(len(names))]])
            out[gone] = np.nan
            conf[gone] = 0.0
        return out, conf

    def predict(
        self, rgbd: np.ndarray, mask: np.ndarray, camera: PinholeCamera, *, frames: np.ndarray | None = None
    ) -> FrontendOutput:
        rgbd, mask = _batch(rgbd, mask)
        idx = _frames(frames, rgbd.shape[0], self.truth.shape[0], "NoisyOracleFrontend.predict")
        pairs = [self._frame(int(f)) for f in idx]
        joints = np.stack([p[0] for p in pairs]) if pairs else np.zeros((0,) + self.truth.shape[1:])
        conf = np.stack([p[1] for p in pairs]) if pairs else np.zeros((0, self.truth.shape[1]))
        return FrontendOutput(joints, conf, np.zeros(conf.shape, bool), self.joint_names)
