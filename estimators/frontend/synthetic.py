"""Synthetic RGBD training and test data: posed dogs rendered from random cameras.

As in RGBD-Dog, the network is trained on synthetic images with known 3D joints. Poses come from
real motion capture (the MANN clips, :func:`mann_poses`) or any other source of world joint
positions ``(N, P, 3)``; each frame is rendered by :func:`~estimators.frontend.render.render` from a
random camera, and only views whose label joints all project inside the image are kept (the paper's
rule). Appearance is randomised per frame (coat colour, per-ellipsoid shade, body thickness, depth
noise) so that a network cannot key on one look.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import PinholeCamera
from .depth import DepthNormalisation
from .encoding import encode_image, encode_joints
from .render import BodyModel, mann_body, random_views, render, views_inside, world_to_camera

__all__ = [
    "PosePool",
    "ViewSampling",
    "Appearance",
    "SyntheticFrames",
    "TrainingBatch",
    "SyntheticRGBD",
    "mann_poses",
    "COAT_COLOURS",
]

COAT_COLOURS = (
    (0.55, 0.38, 0.22),  # brown
    (0.82, 0.63, 0.36),  # golden
    (0.13, 0.11, 0.10),  # black
    (0.90, 0.87, 0.80),  # cream
    (0.50, 0.50, 0.52),  # grey
    (0.62, 0.30, 0.14),  # red
)


@dataclass(frozen=True)
class PosePool:
    """World positions of posed dogs with what rendering and labelling need.

    Attributes
    ----------
    positions : float64 array (N, P, 3)
        World points in metres (Y up): joints, then end sites.
    names : tuple of str (P,)
        Point names (:attr:`skeleton.Skeleton.point_names`: the end site of joint ``Head`` is ``HeadSite``).
    parents : int array (P,)
        Parent point of each point (-1 for the root).
    body : BodyModel
        Ellipsoids over the points.
    clip : tuple of str (N,)
        Source clip of every frame.
    frame : int array (N,)
        Frame index within its clip.
    """

    positions: np.ndarray
    names: tuple[str, ...]
    parents: np.ndarray
    body: BodyModel
    clip: tuple[str, ...] = ()
    frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[-1] != 3 or pos.shape[0] == 0:
            raise ValueError(f"PosePool: positions must have shape (N > 0, P, 3), got {pos.shape}")
        if len(self.names) != pos.shape[1] or np.shape(self.parents) != (pos.shape[1],):
            raise ValueError("PosePool: names and parents must have one entry per point")
        if not np.isfinite(pos).all():
            raise ValueError(f"PosePool: non-finite position in frame {int(np.argwhere(~np.isfinite(pos))[0, 0])}")
        object.__setattr__(self, "positions", pos)

    @property
    def num_frames(self) -> int:
        return self.positions.shape[0]


def mann_poses(paths: Sequence[str | Path] | str | Path, *, step: int = 1, progress: bool = False) -> PosePool:
    """Read MANN BVH clips (a folder or files) into a :class:`PosePool` of joints plus end sites.

    Parameters
    ----------
    paths : folder, file or sequence of files
        BVH clips of the MANN skeleton (read in metres by :func:`skeleton.read_bvh`).
    step : int
        Keep every ``step``-th frame of each clip.
    """
    from tqdm.auto import tqdm

    import skeleton

    if isinstance(paths, (str, Path)):
        p = Path(paths)
        files = sorted(p.glob("*.bvh")) if p.is_dir() else [p]
    else:
        files = [Path(f) for f in paths]
    if not files:
        raise ValueError(f"mann_poses: no BVH files in {paths}")
    if step < 1:
        raise ValueError(f"mann_poses: step must be >= 1, got {step}")
    chunks, clips, frames = [], [], []
    sk = None
    for f in tqdm(files, disable=not progress, desc="read BVH"):
        motion = skeleton.read_bvh(f).subsample(step) if step > 1 else skeleton.read_bvh(f)
        if sk is None:
            sk = motion.skeleton
        elif motion.skeleton.names != sk.names:
            raise ValueError(f"mann_poses: {f} has another skeleton than {files[0]}")
        chunks.append(motion.positions(include_end_sites=True))
        clips += [f.stem] * motion.num_frames
        frames.append(np.arange(motion.num_frames) * step)
    assert sk is not None  # files is not empty
    ends = np.asarray(sk.end_site_parents, dtype=np.int64)
    names = sk.point_names
    parents = np.concatenate([np.asarray(sk.parents, dtype=np.int64), ends])
    body = mann_body(sk.names, sk.parents, ends)
    return PosePool(np.concatenate(chunks), names, parents, body, tuple(clips), np.concatenate(frames))


@dataclass(frozen=True)
class ViewSampling:
    """Random cameras (see :func:`~estimators.frontend.render.random_views`); ``max_tries`` redraws per frame."""

    distance: tuple[float, float] = (1.5, 6.0)
    elevation_deg: tuple[float, float] = (-5.0, 40.0)
    roll_deg: float = 5.0
    target_jitter: float = 0.3
    max_tries: int = 50


@dataclass(frozen=True)
class Appearance:
    """Per-frame randomisation of the look.

    Attributes
    ----------
    colours : coat albedos to choose from (one per frame)
    shade_jitter : relative spread of each ellipsoid's brightness
    thickness : range of a per-frame factor on every radius
    depth_noise : standard deviation (metres) of Gaussian depth noise
    """

    colours: tuple[tuple[float, float, float], ...] = COAT_COLOURS
    shade_jitter: float = 0.15
    thickness: tuple[float, float] = (0.85, 1.15)
    depth_noise: float = 0.003


@dataclass(frozen=True)
class SyntheticFrames:
    """Rendered full-size frames with their labels.

    Attributes
    ----------
    rgbd : float32 array (B, H, W, 4)
        Colour in [0, 1] and depth in metres.
    mask : bool array (B, H, W)
    joints : float64 array (B, J, 3)
        Camera-space label joints in metres (x right, y down, z forward).
    pose_index : int array (B,)
        Row of the pose pool.
    rotation, eye : arrays (B, 3, 3), (B, 3)
        World-to-camera rotation and camera centre of every frame.
    """

    rgbd: np.ndarray
    mask: np.ndarray
    joints: np.ndarray
    pose_index: np.ndarray
    rotation: np.ndarray
    eye: np.ndarray


@dataclass(frozen=True)
class TrainingBatch:
    """Network inputs and targets.

    Attributes
    ----------
    input : float32 array (B, 4, 256, 256)
    target : float64 array (B, J, 3)
        J_3D256 of the label joints.
    clipped : bool array (B, J)
        Targets whose depth fell outside the normalisation's range.
    frames : SyntheticFrames or None
        The full frames (kept only when asked).
    """

    input: np.ndarray
    target: np.ndarray
    clipped: np.ndarray
    frames: SyntheticFrames | None = None


class SyntheticRGBD:
    """Renders random views of a pose pool.

    Parameters
    ----------
    pool : PosePool
    camera : PinholeCamera
        Intrinsics (Kinect v2 depth camera by default).
    labels : sequence of int, optional
        Points of the pool used as label joints (default: all).
    views, appearance : ViewSampling, Appearance
    up : (3,)
        The world's up axis.
    """

    def __init__(
        self,
        pool: PosePool,
        camera: PinholeCamera | None = None,
        *,
        labels: Sequence[int] | None = None,
        views: ViewSampling | None = None,
        appearance: Appearance | None = None,
        up: Sequence[float] = (0.0, 1.0, 0.0),
    ) -> None:
        self.pool = pool
        self.camera = camera or PinholeCamera()
        p = pool.positions.shape[1]
        self.labels = np.arange(p) if labels is None else np.asarray(labels, dtype=np.int64)
        if self.labels.ndim != 1 or self.labels.size == 0 or self.labels.min() < 0 or self.labels.max() >= p:
            raise ValueError(f"SyntheticRGBD: labels must index the pool's {p} points")
        self.views = views or ViewSampling()
        self.appearance = appearance or Appearance()
        self.up = np.asarray(up, dtype=np.float64)

    @property
    def label_names(self) -> tuple[str, ...]:
        return tuple(self.pool.names[i] for i in self.labels)

    def _views(self, positions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        t = positions.shape[0]
        rotation = np.zeros((t, 3, 3))
        eye = np.zeros((t, 3))
        pending = np.arange(t)
        v = self.views
        for _ in range(v.max_tries):
            r, e = random_views(
                positions[pending, 0],
                rng,
                distance=v.distance,
                elevation_deg=v.elevation_deg,
                roll_deg=v.roll_deg,
                target_jitter=v.target_jitter,
                up=self.up,
            )
            cam = world_to_camera(positions[pending][:, self.labels], r, e)
            ok = views_inside(cam, self.camera)
            rotation[pending[ok]], eye[pending[ok]] = r[ok], e[ok]
            pending = pending[~ok]
            if pending.size == 0:
                return rotation, eye
        raise ValueError(
            f"SyntheticRGBD: no view with every joint inside the image after {v.max_tries} tries "
            f"for pool frames {pending[:5].tolist()}; widen ViewSampling.distance"
        )

    def _draw(
        self, n: int | None, rng: np.random.Generator, pose_index: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if pose_index is None:
            if n is None or n < 1:
                raise ValueError("SyntheticRGBD: give n >= 1 or pose_index")
            pose_index = rng.integers(0, self.pool.num_frames, size=n)
        pose_index = np.asarray(pose_index, dtype=np.int64).reshape(-1)
        if pose_index.size == 0 or pose_index.min() < 0 or pose_index.max() >= self.pool.num_frames:
            raise ValueError(f"SyntheticRGBD: pose_index must be non-empty and index the pool's {self.pool.num_frames} frames")
        world = self.pool.positions[pose_index]
        rotation, eye = self._views(world, rng)
        return pose_index, world_to_camera(world, rotation, eye), rotation, eye

    def label_joints(
        self, n: int | None = None, seed: int | Sequence[int] | np.random.Generator | None = None, *, pose_index: np.ndarray | None = None
    ) -> np.ndarray:
        """Camera-space label joints ``(B, J, 3)`` that :meth:`render` with the same arguments gives, without rendering."""
        _, cam, _, _ = self._draw(n, np.random.default_rng(seed), pose_index)
        return cam[:, self.labels]

    def render(
        self, n: int | None = None, seed: int | Sequence[int] | np.random.Generator | None = None, *, pose_index: np.ndarray | None = None,
        progress: bool = False,
    ) -> SyntheticFrames:
        """Render ``n`` random pool frames (or the frames ``pose_index``) from random cameras."""
        rng = np.random.default_rng(seed)
        pose_index, cam, rotation, eye = self._draw(n, rng, pose_index)
        body = self.pool.body
        a = self.appearance
        t, e = cam.shape[0], body.start.size
        coat = np.asarray(a.colours, dtype=np.float64)[rng.integers(0, len(a.colours), size=t)]
        shade = 1.0 + rng.uniform(-a.shade_jitter, a.shade_jitter, size=(t, e, 1))
        colours = np.clip(body.colour[None] / np.asarray(body.colour).mean(0) * coat[:, None] * shade, 0, 1)
        radii = body.radius[None] * rng.uniform(*a.thickness, size=(t, 1))
        out = render(
            cam, body, self.camera, colours=colours, radii=radii, depth_noise=a.depth_noise, seed=rng, progress=progress
        )
        return SyntheticFrames(out.rgbd, out.mask, cam[:, self.labels], pose_index, rotation, eye)

    def training_batch(
        self,
        n: int | None = None,
        seed: int | Sequence[int] | np.random.Generator | None = None,
        *,
        pose_index: np.ndarray | None = None,
        normalisation: DepthNormalisation | None = None,
        keep_frames: bool = False,
    ) -> TrainingBatch:
        """Render, crop and encode a batch: network inputs and J_3D256 targets."""
        frames = self.render(n, seed, pose_index=pose_index)
        encoded = encode_image(frames.rgbd, frames.mask, normalisation)
        target = encode_joints(frames.joints, encoded.transform, self.camera, normalisation)
        return TrainingBatch(encoded.input, target.joints, target.clipped, frames if keep_frames else None)
