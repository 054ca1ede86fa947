"""Synthetic RGBD of a dog: ellipsoids along the skeleton's bones, ray cast in torch.

A :class:`BodyModel` places one ellipsoid on each bone (centre at the bone's middle, long semi-axis
half the bone plus ``overhang`` times the radius, so that neighbouring ellipsoids overlap at the
joints, the two short semi-axes the bone's radius) or a sphere on a point. :func:`render` casts one
ray per pixel against every ellipsoid: with the ray ``z d``, ``d = ((u - cx)/fx, (v - cy)/fy, 1)``,
each ellipsoid is a quadric ``(p - c)^T Q (p - c) = 1`` and the hit is the smaller root of a quadratic
in the depth z itself, whose coefficients over all pixels are two small matrix products. Only pixels
inside a conservative bounding box of the dog (from the ellipsoids' bounding spheres) are cast, in
chunks of frames whose boxes are padded to a common tile, so the work is vectorised over frames,
pixels and ellipsoids. Colour is the hit ellipsoid's colour under Lambertian shading from a light at
the camera plus ambient light.

Images are float32 (depth in metres, colour in [0, 1], background 0); positions are float64 metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from skeleton.skeleton import end_site_names

from .camera import PinholeCamera

__all__ = [
    "BodyModel",
    "Rendering",
    "mann_body",
    "render",
    "look_at",
    "random_views",
    "world_to_camera",
    "views_inside",
]


@dataclass(frozen=True)
class BodyModel:
    """Ellipsoids between pairs of points of a pose.

    Attributes
    ----------
    start, end : int arrays (E,)
        Indices into the pose's points; ``start == end`` gives a sphere.
    radius : float array (E,)
        Short semi-axes in metres.
    colour : float array (E, 3)
        Albedo in [0, 1].
    overhang : float
        How far, in radii, an ellipsoid reaches beyond each end of its bone.
    """

    start: np.ndarray
    end: np.ndarray
    radius: np.ndarray
    colour: np.ndarray
    overhang: float = 0.6

    def __post_init__(self) -> None:
        start = np.asarray(self.start, dtype=np.int64)
        end = np.asarray(self.end, dtype=np.int64)
        radius = np.asarray(self.radius, dtype=np.float64)
        colour = np.asarray(self.colour, dtype=np.float64)
        e = start.shape[0]
        if start.shape != (e,) or end.shape != (e,) or radius.shape != (e,) or colour.shape != (e, 3):
            raise ValueError(
                "BodyModel: start, end, radius must be (E,) and colour (E, 3); got "
                f"{start.shape}, {end.shape}, {radius.shape}, {colour.shape}"
            )
        if e == 0:
            raise ValueError("BodyModel: no ellipsoids")
        if np.any(radius <= 0) or not np.isfinite(radius).all():
            raise ValueError("BodyModel: radii must be positive and finite")
        if np.any(start < 0) or np.any(end < 0):
            raise ValueError("BodyModel: point indices must be non-negative")
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "end", end)
        object.__setattr__(self, "radius", radius)
        object.__setattr__(self, "colour", np.clip(colour, 0.0, 1.0))

    @property
    def num_points(self) -> int:
        """Smallest number of pose points the body needs."""
        return int(max(self.start.max(), self.end.max())) + 1

    @classmethod
    def from_parents(
        cls, parents: Sequence[int] | np.ndarray, radius: float | Sequence[float] | np.ndarray = 0.03,
        colour: Sequence[float] = (0.6, 0.45, 0.3)
    ) -> BodyModel:
        """One ellipsoid per bone ``parents[i] -> i`` (radius per child point, or one for all)."""
        parents = np.asarray(parents, dtype=np.int64)
        radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), parents.shape)
        child = np.flatnonzero(parents >= 0)
        return cls(parents[child], child, radius[child], np.tile(np.asarray(colour, float), (child.size, 1)))

    def with_colour(self, colour: np.ndarray) -> BodyModel:
        """The same body with other albedos ``(E, 3)``."""
        return BodyModel(self.start, self.end, self.radius, colour, self.overhang)


# radii in metres of the MANN dog's bones, keyed by the bone's child joint (``<Joint>Site`` for end sites, :func:`skeleton.skeleton.end_site_names`)
_MANN_RADII = {
    "Hips_sphere": 0.095,
    "Head_sphere": 0.07,
    "Spine1": 0.105,
    "Neck": 0.115,
    "Head": 0.06,
    "HeadSite": 0.042,
    "LeftShoulder": 0.07,
    "LeftArm": 0.055,
    "LeftForeArm": 0.04,
    "LeftHand": 0.026,
    "LeftHandSite": 0.024,
    "LeftUpLeg": 0.07,
    "LeftLeg": 0.05,
    "LeftFoot": 0.028,
    "LeftFootSite": 0.024,
    "Tail": 0.03,
    "Tail1": 0.024,
    "Tail1Site": 0.018,
}


def mann_body(
    names: Sequence[str],
    parents: Sequence[int] | np.ndarray,
    end_site_parents: Sequence[int] | np.ndarray = (),
    *,
    size: float = 1.0,
    colour: Sequence[float] = (0.55, 0.38, 0.22),
) -> BodyModel:
    """A dog body for the MANN skeleton (names such as ``Hips``, ``Spine1``, ``LeftForeArm``).

    Parameters
    ----------
    names, parents : (J,)
        Joint names and parents of the skeleton.
    end_site_parents : (E,)
        Parent joint of every end site; end site k is pose point ``J + k``
        (as in ``Motion.positions(include_end_sites=True)``).
    size : float
        Factor on every radius.
    colour : (3,)
        Albedo of the coat; the torso is drawn a little lighter, the paws darker.

    Unknown joint names get a radius of 0.03 m; zero-length bones (MANN's Hips -> Spine) are dropped.
    """
    names = list(names)
    parents = np.asarray(parents, dtype=np.int64)
    ends = np.asarray(end_site_parents, dtype=np.int64)
    j = len(names)
    if parents.shape != (j,):
        raise ValueError(f"mann_body: parents must have shape ({j},), got {parents.shape}")
    start, end, radius, tint = [], [], [], []
    bones = [(int(parents[i]), i, names[i]) for i in range(j) if parents[i] >= 0]
    bones += [(int(p), j + k, site) for k, (p, site) in enumerate(zip(ends, end_site_names(names, ends), strict=True))]
    # spheres: the skull on the head joint, the rump on the hips
    bones += [(names.index(n), names.index(n), n + "_sphere") for n in ("Head", "Hips") if n in names]
    base = np.asarray(colour, dtype=np.float64)
    for a, b, name in bones:
        generic = name.replace("Right", "Left")
        start.append(a)
        end.append(b)
        radius.append(size * _MANN_RADII.get(generic, 0.03))
        if generic in ("Spine1", "Neck"):
            tint.append(np.clip(base * 1.15, 0, 1))
        elif generic.endswith("Site") and ("Hand" in generic or "Foot" in generic):
            tint.append(base * 0.6)
        else:
            tint.append(base)
    return BodyModel(np.array(start), np.array(end), np.array(radius), np.array(tint))


@dataclass(frozen=True)
class Rendering:
    """Rendered frames.

    Attributes
    ----------
    depth : float32 array (T, H, W)
        Camera-space z in metres, 0 on the background.
    colour : float32 array (T, H, W, 3)
        Shaded colour in [0, 1], 0 on the background.
    mask : bool array (T, H, W)
        The dog's pixels.
    """

    depth: np.ndarray
    colour: np.ndarray
    mask: np.ndarray

    @property
    def rgbd(self) -> np.ndarray:
        """``(T, H, W, 4)`` float32: colour and depth."""
        return np.concatenate([self.colour, self.depth[..., None]], axis=-1)


def _ellipsoids(
    points: torch.Tensor, body: BodyModel, radii: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centres (T, E, 3), quadric matrices Q (T, E, 3, 3) and bounding radii (T, E); radii (T, E)."""
    a = points[:, body.start]
    b = points[:, body.end]
    r = radii
    centre = 0.5 * (a + b)
    axis = b - a
    half = 0.5 * axis.norm(dim=-1)
    unit = axis / half.clamp_min(1e-9)[..., None] / 2.0
    long = half + body.overhang * r
    sphere = half < 1e-6
    long = torch.where(sphere, r.expand_as(long), long)
    unit = torch.where(sphere[..., None], torch.zeros_like(unit), unit)
    outer = unit[..., :, None] * unit[..., None, :]
    eye = torch.eye(3, dtype=points.dtype)
    q = outer / long[..., None, None] ** 2 + (eye - outer) / r[..., None, None] ** 2
    return centre, q, torch.maximum(long, r)


def _boxes(centre: torch.Tensor, bound: torch.Tensor, camera: PinholeCamera) -> np.ndarray:
    """Conservative pixel boxes ``(T, 4)`` = (row0, row1, col0, col1) of the dog; full image when too near."""
    x, y, z = centre.unbind(-1)
    near = z - bound
    far = z + bound

    def extent(p: torch.Tensor, f: float, c: float) -> tuple[torch.Tensor, torch.Tensor]:
        hi = torch.where(p + bound >= 0, (p + bound) / near, (p + bound) / far)
        lo = torch.where(p - bound <= 0, (p - bound) / near, (p - bound) / far)
        return f * lo + c, f * hi + c

    u0, u1 = extent(x, camera.fx, camera.cx)
    v0, v1 = extent(y, camera.fy, camera.cy)
    too_near = (near < 0.05).any(dim=-1)
    box = torch.stack(
        [v0.min(-1).values.floor() - 1, v1.max(-1).values.ceil() + 1, u0.min(-1).values.floor() - 1, u1.max(-1).values.ceil() + 1],
        dim=-1,
    )
    limits = torch.tensor([camera.height - 1, camera.height - 1, camera.width - 1, camera.width - 1], dtype=box.dtype)
    box = torch.minimum(box.clamp_min(0), limits)
    full = torch.tensor([0, camera.height - 1, 0, camera.width - 1], dtype=box.dtype)
    box = torch.where(too_near[:, None], full, box)
    return box.to(torch.int64).numpy()


def _render_chunk(
    points: torch.Tensor,
    body: BodyModel,
    camera: PinholeCamera,
    colours: torch.Tensor,
    radii: torch.Tensor,
    ambient: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = points.shape[0]
    centre, q, bound = _ellipsoids(points, body, radii)
    boxes = _boxes(centre, bound, camera)
    th = int((boxes[:, 1] - boxes[:, 0]).max()) + 1
    tw = int((boxes[:, 3] - boxes[:, 2]).max()) + 1
    rows = torch.as_tensor(boxes[:, 0])[:, None] + torch.arange(th)[None]  # (T, th)
    cols = torch.as_tensor(boxes[:, 2])[:, None] + torch.arange(tw)[None]  # (T, tw)
    f = torch.float32
    du = ((cols.to(f) - camera.cx) / camera.fx)[:, None, :].expand(t, th, tw).reshape(t, -1)
    dv = ((rows.to(f) - camera.cy) / camera.fy)[:, :, None].expand(t, th, tw).reshape(t, -1)
    one = torch.ones_like(du)
    mono = torch.stack([du * du, dv * dv, one, 2 * du * dv, 2 * du, 2 * dv], dim=-1)  # (T, P, 6)
    qf = q.to(f)
    coeffs = torch.stack(
        [qf[..., 0, 0], qf[..., 1, 1], qf[..., 2, 2], qf[..., 0, 1], qf[..., 0, 2], qf[..., 1, 2]], dim=1
    )  # (T, 6, E)
    qc = torch.einsum("teij,tej->tie", q, centre)  # (T, 3, E), float64
    cqc = torch.einsum("tie,tei->te", qc, centre) - 1.0  # (T, E)
    dirs = torch.stack([du, dv, one], dim=-1)  # (T, P, 3)
    big_a = torch.bmm(mono, coeffs)
    big_b = torch.bmm(dirs, qc.to(f))
    # an ellipsoid around the camera (c^T Q c <= 1) is never hit: its C becomes +inf
    big_c = torch.where(cqc > 0, cqc, torch.full_like(cqc, float("inf"))).to(f)[:, None, :]
    disc = torch.addcmul(big_b * big_b, big_a, big_c, value=-1.0)
    miss = disc < 0
    z = (big_b - disc.clamp_min_(0).sqrt_()).div_(big_a)
    z.masked_fill_(miss | (z <= 0), float("inf"))
    zmin, idx = z.min(dim=-1)  # (T, P)
    inside = torch.isfinite(zmin)
    # shading: normal Q (p - c) of the hit ellipsoid, light at the camera
    p = zmin.clamp_max(1e6)[..., None] * dirs
    qh = torch.gather(qf, 1, idx[..., None, None].expand(-1, -1, 3, 3))
    ch = torch.gather(centre.to(f), 1, idx[..., None].expand(-1, -1, 3))
    n = torch.einsum("tpij,tpj->tpi", qh, p - ch)
    lam = (-(n * dirs).sum(-1) / (n.norm(dim=-1) * dirs.norm(dim=-1)).clamp_min(1e-12)).clamp(0, 1)
    albedo = torch.gather(colours, 1, idx[..., None].expand(-1, -1, 3))
    shade = ambient + (1 - ambient) * lam
    rgb = albedo * shade[..., None] * inside[..., None]
    depth = torch.where(inside, zmin, torch.zeros_like(zmin))
    return (
        depth.reshape(t, th, tw).numpy(),
        rgb.reshape(t, th, tw, 3).numpy(),
        inside.reshape(t, th, tw).numpy(),
        boxes,
    )


def render(
    points: np.ndarray,
    body: BodyModel,
    camera: PinholeCamera | None = None,
    *,
    colours: np.ndarray | None = None,
    radii: np.ndarray | None = None,
    ambient: float = 0.35,
    depth_noise: float = 0.0,
    seed: int | Sequence[int] | np.random.Generator | None = None,
    chunk: int = 8,
    progress: bool = False,
) -> Rendering:
    """Render depth, colour and mask of posed bodies seen by a pinhole camera.

    Parameters
    ----------
    points : array (T, P, 3)
        Camera-space points of every frame in metres (x right, y down, z forward).
    body : BodyModel
        Ellipsoids between the points.
    camera : PinholeCamera
        Intrinsics (defaults to the Kinect v2 depth camera).
    colours : array (T, E, 3), optional
        Per-frame albedos (default: the body's).
    radii : array (T, E), optional
        Per-frame radii in metres (default: the body's).
    ambient : float
        Ambient share of the shading in [0, 1].
    depth_noise : float
        Standard deviation in metres of Gaussian noise added to the dog's depth (0: none).
    seed : int or Generator
        For the depth noise.
    chunk : int
        Frames cast together.
    progress : bool
        Show a tqdm bar over chunks.
    """
    camera = camera or PinholeCamera()
    points = np.array(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"render: points must have shape (T, P, 3), got {points.shape}")
    if points.shape[1] < body.num_points:
        raise ValueError(f"render: the body needs {body.num_points} points per frame, got {points.shape[1]}")
    if not np.isfinite(points).all():
        frame = int(np.argwhere(~np.isfinite(points))[0, 0])
        raise ValueError(f"render: non-finite point in frame {frame}")
    if not 0.0 <= ambient <= 1.0:
        raise ValueError(f"render: ambient must lie in [0, 1], got {ambient}")
    t_all, e = points.shape[0], body.start.size
    if colours is None:
        colours = np.broadcast_to(body.colour, (t_all, e, 3))
    colours = np.array(colours, dtype=np.float32)
    if colours.shape != (t_all, e, 3):
        raise ValueError(f"render: colours must have shape ({t_all}, {e}, 3), got {colours.shape}")
    if radii is None:
        radii = np.broadcast_to(body.radius, (t_all, e))
    radii = np.array(radii, dtype=np.float64)  # a writable copy for torch
    if radii.shape != (t_all, e) or not (radii > 0).all():
        raise ValueError(f"render: radii must be positive with shape ({t_all}, {e}), got {radii.shape}")
    depth = np.zeros((t_all, camera.height, camera.width), np.float32)
    rgb = np.zeros((t_all, camera.height, camera.width, 3), np.float32)
    mask = np.zeros((t_all, camera.height, camera.width), bool)
    chunk = max(1, int(chunk))
    with torch.no_grad():
        # cast frames of similar box sizes together, so that the common tiles waste little
        centre, _, bound = _ellipsoids(torch.from_numpy(points), body, torch.from_numpy(radii))
        boxes = _boxes(centre, bound, camera)
        order = np.argsort((boxes[:, 1] - boxes[:, 0] + 1) * (boxes[:, 3] - boxes[:, 2] + 1), kind="stable")
        starts = range(0, t_all, chunk)
        for s in tqdm(starts, disable=not progress, desc="render", unit="chunk"):
            frames = order[s : s + chunk]
            d, c, m, boxes = _render_chunk(
                torch.from_numpy(points[frames]),
                body,
                camera,
                torch.from_numpy(np.ascontiguousarray(colours[frames])),
                torch.from_numpy(radii[frames]),
                ambient,
            )
            for i, (r0, r1, c0, c1) in enumerate(boxes):
                h, w, k = r1 - r0 + 1, c1 - c0 + 1, frames[i]
                depth[k, r0 : r1 + 1, c0 : c1 + 1] = d[i, :h, :w]
                rgb[k, r0 : r1 + 1, c0 : c1 + 1] = c[i, :h, :w]
                mask[k, r0 : r1 + 1, c0 : c1 + 1] = m[i, :h, :w]
    if depth_noise > 0:
        rng = np.random.default_rng(seed)
        noise = rng.normal(0.0, depth_noise, size=depth.shape).astype(np.float32)
        depth = np.where(mask, depth + noise, 0.0).astype(np.float32)
    return Rendering(depth, rgb, mask)


def look_at(eye: np.ndarray, target: np.ndarray, up: Sequence[float] | np.ndarray = (0.0, 1.0, 0.0),
            roll: np.ndarray | float = 0.0) -> np.ndarray:
    """World-to-camera rotations ``(..., 3, 3)`` of cameras at ``eye (..., 3)`` looking at ``target``.

    Rows of the result are the camera's x (right), y (down) and z (forward) axes in world
    coordinates; ``roll`` (radians, ``(...)``) turns the camera about its forward axis.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    forward = target - eye
    fn = np.linalg.norm(forward, axis=-1, keepdims=True)
    if np.any(fn < 1e-9):
        raise ValueError("look_at: eye and target coincide")
    forward = forward / fn
    right = np.cross(forward, up)
    rn = np.linalg.norm(right, axis=-1, keepdims=True)
    if np.any(rn < 1e-9):
        raise ValueError("look_at: the view direction is parallel to up")
    right = right / rn
    down = np.cross(forward, right)
    roll = np.asarray(roll, dtype=np.float64)[..., None]
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, forward], axis=-2)


def world_to_camera(points: np.ndarray, rotation: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """World points ``(T, P, 3)`` to camera space with rotations ``(T, 3, 3)`` and centres ``(T, 3)``."""
    points = np.asarray(points, dtype=np.float64)
    return np.einsum("tij,tpj->tpi", rotation, points - np.asarray(eye)[:, None, :])


def random_views(
    targets: np.ndarray,
    rng: np.random.Generator,
    *,
    distance: tuple[float, float] = (1.5, 6.0),
    elevation_deg: tuple[float, float] = (-5.0, 40.0),
    roll_deg: float = 5.0,
    target_jitter: float = 0.3,
    up: Sequence[float] | np.ndarray = (0.0, 1.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Random cameras around points ``targets (T, 3)`` (e.g. the dog's root) in a Y-up world.

    Distance uniform in ``distance`` (metres), azimuth uniform in [0, 2 pi), elevation uniform in
    ``elevation_deg`` above the horizontal, roll uniform in ``+- roll_deg``, the aim displaced by up to
    ``target_jitter`` metres per axis. Returns world-to-camera rotations ``(T, 3, 3)`` and the cameras'
    centres ``(T, 3)``.
    """
    targets = np.asarray(targets, dtype=np.float64)
    t = int(targets.shape[0])
    up_v: np.ndarray = np.asarray(up, dtype=np.float64)
    up_v = up_v / np.linalg.norm(up_v)
    # an orthonormal frame (h1, up, h2) of the world
    h1 = np.cross(up_v, [1.0, 0.0, 0.0] if abs(up_v[0]) < 0.9 else [0.0, 0.0, 1.0])
    h1 /= np.linalg.norm(h1)
    h2 = np.cross(h1, up_v)
    dist = rng.uniform(distance[0], distance[1], size=t)
    az = rng.uniform(0.0, 2 * np.pi, size=t)
    el = np.deg2rad(rng.uniform(elevation_deg[0], elevation_deg[1], size=t))
    roll = np.deg2rad(rng.uniform(-roll_deg, roll_deg, size=t))
    aim = targets + rng.uniform(-target_jitter, target_jitter, size=(t, 3))
    direction = (
        (np.cos(el) * np.cos(az))[:, None] * h1 + np.sin(el)[:, None] * up_v + (np.cos(el) * np.sin(az))[:, None] * h2
    )
    eye = aim + dist[:, None] * direction
    return look_at(eye, aim, up_v, roll), eye


def views_inside(points_cam: np.ndarray, camera: PinholeCamera, *, min_depth: float = 0.2, max_depth: float = 8.0) -> np.ndarray:
    """Frames ``(T,)`` whose points ``(T, P, 3)`` all lie in front of the camera and project inside the image."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    z = points_cam[..., 2]
    ok = np.asarray((z > min_depth).all(-1) & (z < max_depth).all(-1))
    safe = np.where(ok[:, None, None], points_cam, np.array([0.0, 0.0, 1.0]))
    return ok & camera.contains(camera.project(safe)).all(-1)
