"""Procedural dog gaits: plausible walk, trot and canter for any quadruped skeleton with the dog's parts.

This is the embedded default data of the product (it needs no motion-capture files). A gait is built on
a *neutral pose* (local rotations of a dog standing, see :func:`neutral_pose`) in four steps:

1. **Root.** The body travels forward (the direction from the root to the head, whatever the root's own
   axes: MANN's dog faces -x of its hip frame) at ``speed``, optionally turning at ``turn_rate``; the
   root bobs up and down and pitches, rolls and yaws a little with the stride.
2. **Spine, head, tail.** Their joints bend about the body's lateral axis (spine flexion in the canter,
   the head bob) and about its vertical axis (lateral bending of the spine, the tail wag), the angle of a
   part shared among its joints.
3. **Footfalls.** Each leg has a phase offset in the stride (walk: lateral sequence LH, LF, RH, RF a
   quarter stride apart; trot: diagonal pairs half a stride apart; canter: a three-beat right-lead
   canter) and a duty factor (the share of the stride its paw is on the ground). During stance the paw
   is planted on the ground (y = 0) where the neutral paw is at mid-stance; during swing it moves, in
   the body's ground frame, to the next footfall along an arc of height ``step_height``. The stride
   frequency is raised where needed so that the stance sweep stays within :data:`MAX_SWEEP` leg lengths.
4. **Legs.** Each leg joint flexes about one axis: the body's lateral axis, or for MANN the principal
   axis of that joint's rotations in the data. The paw (the leg's last bone) keeps its neutral angle to
   the body in stance and folds by up to ``paw_fold`` in swing (front paws back, hind paws forward). The
   flexion angles are found by damped, projected Gauss-Newton on the paw's position and angle (closed-form
   Jacobian, all frames at once), with a penalty that keeps the leg near its neutral shape
   (:data:`FRONT_LEG_STIFFNESS`, :data:`HIND_LEG_STIFFNESS`) and joint limits: for MANN the 0.5th-99.5th
   percentile of each joint's angle in the data, otherwise the generic limits of ``_flexion_limits``
   (knees and elbows keep their bend direction).

Neutral pose: for the MANN skeleton, the chordal mean local rotation of every joint over the upright
frames (hip higher than 0.38 m, hip y axis within 25 degrees of vertical) of five MANN training clips of
locomotion (:data:`NEUTRAL_CLIPS`), with each joint's flexion axis and range (:func:`fit_neutral_pose`),
shipped as ``skeleton/data/mann_neutral_pose.json`` (fitted parameters only, with the MANN attribution;
regenerate with ``python bench/make_skeleton_data.py``). Other skeletons use their rest pose if it stands
(every leg's tip lies below its first joint by more than half the leg's length, as RGBD-Dog's does) and
otherwise a pose built from the part partition (:func:`neutral_pose`).

Checked by ``tests/skeleton/test_gaits.py``: on MANN every joint's rotation from the neutral pose stays
within the per-axis range of the upright frames of eight MANN training clips (5 degrees margin); paws
come within 2 cm of the ground and lift in every stride; no joint goes more than 1 cm below the ground
and no paw more than 3 cm (the leg IK does not always reach: paws sink up to about 2 cm at the ends of
the joint ranges) on MANN, RGBD-Dog and a skeleton with a constructed neutral pose.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from .dogs import LEGS
from .neutral import (  # noqa: F401 - the neutral pose and the leg chains live in skeleton.neutral
    MANN_ATTRIBUTION,
    NEUTRAL_CLIPS,
    NeutralPose,
    _check_parts,
    _default_parts,
    _fk,
    _leg_chain,
    fit_neutral_pose,
    neutral_pose,
)
from .rotations import axis_angle_to_matrix
from .skeleton import Motion, Skeleton

__all__ = [
    "GaitParameters",
    "GAITS",
    "LEG_PARTS",
    "NEUTRAL_CLIPS",
    "generate",
    "Route",
    "neutral_pose",
    "fit_neutral_pose",
    "NeutralPose",
]

LEG_PARTS = LEGS



@dataclass(frozen=True)
class GaitParameters:
    """The parameters of one gait (angles in radians, lengths in metres, frequencies in Hz).

    Parameters
    ----------
    name
        ``"walk"``, ``"trot"``, ``"canter"`` or a user's name.
    speed
        Forward speed (m/s).
    stride_frequency
        Strides per second at ``speed``.
    duty_factor
        Share of a stride each paw is on the ground.
    phases
        Leg part -> phase offset of its footfall, in strides.
    step_height
        Paw lift at mid swing.
    bob, bob_per_stride
        Amplitude of the root's vertical oscillation and its number of cycles per stride.
    pitch, roll, yaw
        Amplitudes of the root's oscillations (once per stride; pitch ``bob_per_stride`` times).
    spine_bend, spine_flex
        Lateral bending and flexion of the spine (whole spine, once per stride).
    head_bob
        Flexion of the neck and head (``bob_per_stride`` cycles per stride).
    tail_wag, tail_frequency
        Tail wag amplitude (whole tail) and frequency (Hz, independent of the stride).
    tail_raise
        Constant tail elevation added to the neutral pose (positive: up).
    paw_fold
        How far the paw (each leg's last bone) folds back at mid swing; in stance it keeps its neutral
        angle to the body.
    """

    name: str
    speed: float
    stride_frequency: float
    duty_factor: float
    phases: Mapping[str, float]
    step_height: float
    bob: float
    bob_per_stride: int
    pitch: float
    roll: float
    yaw: float
    spine_bend: float
    spine_flex: float
    head_bob: float
    tail_wag: float
    tail_frequency: float
    tail_raise: float = 0.0
    paw_fold: float = math.radians(40.0)

    def __post_init__(self) -> None:
        if not (self.speed >= 0 and math.isfinite(self.speed)):
            raise ValueError(f"{self.name}: speed must be >= 0 m/s, got {self.speed}")
        if not (self.stride_frequency > 0 and math.isfinite(self.stride_frequency)):
            raise ValueError(f"{self.name}: stride_frequency must be positive, got {self.stride_frequency}")
        if not 0.05 <= self.duty_factor <= 0.95:
            raise ValueError(f"{self.name}: duty_factor must be in [0.05, 0.95], got {self.duty_factor}")
        if set(self.phases) != set(LEG_PARTS):
            raise ValueError(f"{self.name}: phases must name the legs {LEG_PARTS}, got {sorted(self.phases)}")
        object.__setattr__(self, "phases", {k: float(v) for k, v in self.phases.items()})


_deg = math.radians

#: The built-in gaits (speeds and stride frequencies of a medium dog, about 0.5 m at the withers).
GAITS: dict[str, GaitParameters] = {
    "walk": GaitParameters(
        "walk", speed=0.9, stride_frequency=1.6, duty_factor=0.6,
        phases={"back_left_leg": 0.0, "front_left_leg": 0.25, "back_right_leg": 0.5, "front_right_leg": 0.75},
        step_height=0.05, bob=0.008, bob_per_stride=2, pitch=_deg(1.5), roll=_deg(2.0), yaw=_deg(2.0),
        spine_bend=_deg(4.0), spine_flex=_deg(0.0), head_bob=_deg(4.0), tail_wag=_deg(15.0),
        tail_frequency=1.5,
    ),
    "trot": GaitParameters(
        "trot", speed=1.8, stride_frequency=2.2, duty_factor=0.45,
        phases={"back_left_leg": 0.0, "front_right_leg": 0.0, "back_right_leg": 0.5, "front_left_leg": 0.5},
        step_height=0.07, bob=0.012, bob_per_stride=2, pitch=_deg(1.0), roll=_deg(1.5), yaw=_deg(1.5),
        spine_bend=_deg(3.0), spine_flex=_deg(0.0), head_bob=_deg(3.0), tail_wag=_deg(10.0),
        tail_frequency=2.0, tail_raise=_deg(5.0),
    ),
    "canter": GaitParameters(
        "canter", speed=3.2, stride_frequency=2.6, duty_factor=0.3,
        phases={"back_left_leg": 0.0, "back_right_leg": 0.18, "front_left_leg": 0.22, "front_right_leg": 0.42},
        step_height=0.08, bob=0.025, bob_per_stride=1, pitch=_deg(5.0), roll=_deg(1.0), yaw=_deg(1.0),
        spine_bend=_deg(2.0), spine_flex=_deg(6.0), head_bob=_deg(6.0), tail_wag=_deg(5.0),
        tail_frequency=2.1, tail_raise=_deg(10.0),
    ),
}


# ---------------------------------------------------------------------------------------------- helpers
def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` about unit axes ``(..., 3)`` (broadcast) by ``angle`` ``(...)``."""
    v = np.asarray(axis, dtype=np.float64) * np.asarray(angle, dtype=np.float64)[..., None]
    return axis_angle_to_matrix(torch.from_numpy(np.ascontiguousarray(v))).numpy()




#: Relative stiffness of a leg's joints in the leg IK, proximal to distal (further joints take the last
#: value): the scapula barely swings, the carpus and hock flex most (as in MANN's upright frames, where the
#: scapula joints stay within 20 degrees of their mean and the carpus and hock span 100 degrees).
FRONT_LEG_STIFFNESS = (20.0, 1.0, 1.5, 0.3)
HIND_LEG_STIFFNESS = (2.0, 1.0, 0.3)

#: How far (in leg lengths) the root is lowered below the neutral pose's standing height, so that the
#: legs are flexed and can both extend and shorten.
CROUCH = 0.02

#: Weight of the paw-angle residual in the leg IK relative to the paw-position residual (stance, swing).
PAW_WEIGHT = (0.2, 0.2)

#: Joint limits of the leg IK (radians), see ``_flexion_limits``.
BASE_SWING = math.radians(40.0)
STRAIGHT = math.radians(20.0)
STRAIGHT_SWING = math.radians(40.0)
MAX_FLEXION = math.radians(50.0)

#: Largest stance sweep (paw travel relative to the body during stance) in leg lengths; the stride
#: frequency is raised where ``speed * duty_factor / stride_frequency`` would exceed it.
MAX_SWEEP = 0.6


# ---------------------------------------------------------------------------------------------- generator
def _root_path(t: np.ndarray, speed: float, turn_rate: float, heading: float, start: np.ndarray):
    """Ground position ``(..., 2)`` (x, z) and travel heading ``(...)`` at times ``t`` (closed form)."""
    th = heading + turn_rate * t
    if abs(turn_rate) < 1e-12:
        x = start[0] + speed * t * math.cos(heading)
        z = start[1] - speed * t * math.sin(heading)
    else:
        x = start[0] + speed / turn_rate * (np.sin(th) - math.sin(heading))
        z = start[1] + speed / turn_rate * (np.cos(th) - math.cos(heading))
    return np.stack([x, z], axis=-1), th


def _yaw(a: np.ndarray) -> np.ndarray:
    return _axis_angle(np.array([0.0, 1.0, 0.0]), a)


def _footfall(tm: np.ndarray, tip0: np.ndarray, path: tuple, psi: float) -> np.ndarray:
    """Ground points ``(T, 3)`` under the neutral tip ``tip0`` (root heading frame) at times ``tm``."""
    gp, th = _root_path(tm, *path)
    off = _yaw(th - psi) @ np.array([tip0[0], 0.0, tip0[2]])
    return np.stack([gp[:, 0] + off[:, 0], np.zeros_like(tm), gp[:, 1] + off[:, 2]], axis=-1)


def _ground_frame(points: np.ndarray, tm: np.ndarray, path: tuple, inverse: bool = False) -> np.ndarray:
    """World points ``(T, 3)`` in the body's ground frame at times ``tm`` (its position, travel heading),
    or back to the world with ``inverse``."""
    gp, th = _root_path(tm, *path)
    origin = np.stack([gp[:, 0], np.zeros_like(tm), gp[:, 1]], axis=-1)
    Ry = _yaw(th)
    if inverse:
        return np.einsum("tij,tj->ti", Ry, points) + origin
    return np.einsum("tji,tj->ti", Ry, points - origin)


@dataclass(frozen=True)
class Route:
    """How the body travels: forward at ``speed`` along a circle (a line when ``turn_rate`` is 0).

    Parameters
    ----------
    speed
        Forward speed (m/s); None: the gait's. Without a stride frequency given, the stride frequency
        follows ``f = f_gait * sqrt(speed / speed_gait)`` (faster dogs take longer and quicker strides).
    turn_rate
        Rate of turning (rad/s, positive: to the left, about +y).
    heading
        Initial heading (rad).
    start
        Initial ground position ``(x, z)`` (m).
    """

    speed: float | None = None
    turn_rate: float = 0.0
    heading: float = 0.0
    start: tuple[float, float] = (0.0, 0.0)


_ROUTE_FIELDS = ("speed", "turn_rate", "heading", "start")


def generate(
    skeleton: Skeleton,
    gait: str | GaitParameters = "trot",
    *,
    duration: float = 4.0,
    fps: float = 60.0,
    route: Route | None = None,
    parts: Mapping[str, Sequence[str]] | None = None,
    neutral: NeutralPose | np.ndarray | None = None,
    variation: float = 0.1,
    seed: int | np.random.Generator | None = 0,
    name: str | None = None,
    **overrides: Any,
) -> Motion:
    """A procedural gait of a quadruped (see the module docstring).

    Parameters
    ----------
    skeleton
        Any skeleton with the dog's parts (``parts``; default: MANN's or RGBD-Dog's partition).
    gait
        ``"walk"``, ``"trot"``, ``"canter"`` or :class:`GaitParameters`.
    duration, fps
        Length (s) and frame rate (Hz) of the motion.
    route
        How the body travels (:class:`Route`: speed, turn rate, initial heading and ground position);
        its fields can also be given as keywords (``speed=``, ``turn_rate=``, ``heading=``, ``start=``),
        not both.
    parts
        Part name -> joint names; needs the four legs, ``spine`` (with the root), ``head`` and ``tail``.
    neutral
        A :class:`NeutralPose` or ``(J, 3, 3)`` neutral local rotations (root relative to the heading);
        default :func:`neutral_pose`.
    variation
        Relative size of the seeded random variation of amplitudes, frequencies and phases (0: none).
    seed
        Seed or generator of that variation.
    name
        The motion's name (default ``"<gait> <speed> m/s"``).
    **overrides
        A :class:`Route` field, or any other :class:`GaitParameters` field (e.g. ``duty_factor``,
        ``phases``, ``step_height``, ``head_bob``, ``tail_wag``). ``stride_frequency`` is used as given;
        otherwise the frequency is raised where needed so that the stance sweep ``speed * duty_factor / f``
        stays within :data:`MAX_SWEEP` leg lengths.

    Returns
    -------
    Motion
        ``round(duration * fps)`` frames: local rotations, root translation (metres, y up, ground y = 0).
    """
    if not isinstance(skeleton, Skeleton):
        raise ValueError(f"skeleton must be a Skeleton, got {type(skeleton).__name__}")
    route = _route(route, overrides)
    g, user_frequency = _gait(gait, route.speed, overrides)
    n = _num_frames(duration, fps, route)
    rng = np.random.default_rng(seed)
    parts_idx = _check_parts(skeleton, parts if parts is not None else _default_parts(skeleton))
    pose = _neutral(skeleton, parts, neutral)
    chains = {leg: _leg_chain(skeleton, parts_idx[leg], leg) for leg in LEG_PARTS}
    v = _Variation.draw(g, variation, rng)
    geo = _Geometry.of(skeleton, pose, parts_idx, chains)
    f = g.stride_frequency
    if not user_frequency:
        f = max(f, g.speed * g.duty_factor / (MAX_SWEEP * geo.leg_len))
    t = np.arange(n) / fps
    path = (g.speed, route.turn_rate, route.heading, _start(route.start))
    rots, root = _body_motion(skeleton, g, geo, parts_idx, v, f, t, path)
    # body FK (legs neutral) gives each leg's base and its frame
    P, G = _fk(skeleton, rots, root)
    for leg in LEG_PARTS:
        theta = _leg_angles(chains[leg], leg, g, geo, v, f, t, path, P, G)
        for i, j in enumerate(chains[leg].joints):
            a = geo.G0[skeleton.parents[j]].T @ geo.flex_axes[j]  # the joint's axis in its parent's frame
            rots[:, j] = _axis_angle(a, theta[:, i]) @ rots[:, j]
    label = name if name is not None else f"{g.name} {g.speed:g} m/s"
    return Motion(skeleton, rots, root, None, float(fps), label)


def _route(route: Route | None, overrides: dict[str, Any]) -> Route:
    """``route`` (default ``Route()``) with the route keywords of ``overrides`` (taken out of it)."""
    given = {k: overrides.pop(k) for k in _ROUTE_FIELDS if k in overrides}
    if route is None:
        return Route(**given)
    if not isinstance(route, Route):
        raise ValueError(f"route must be a Route, got {type(route).__name__}")
    if given:
        raise ValueError(f"give {sorted(given)} in route or as keywords, not both")
    return route


def _gait(gait: str | GaitParameters, speed: float | None, overrides: dict[str, Any]) -> tuple[GaitParameters, bool]:
    """The gait's parameters with the overrides and the speed; and whether the stride frequency was given."""
    if isinstance(gait, str):
        if gait not in GAITS:
            raise ValueError(f"unknown gait {gait!r}; choose from {list(GAITS)} or pass GaitParameters")
        g = GAITS[gait]
    elif isinstance(gait, GaitParameters):
        g = gait
    else:
        raise ValueError(f"gait must be a name or GaitParameters, got {type(gait).__name__}")
    bad = sorted(set(overrides) - set(GaitParameters.__dataclass_fields__) - {"name"})
    if bad:
        raise ValueError(f"unknown gait parameters {bad}")
    user_frequency = "stride_frequency" in overrides
    if speed is not None:
        if not (speed >= 0 and math.isfinite(speed)):
            raise ValueError(f"speed must be >= 0 m/s, got {speed}")
        if not user_frequency:
            overrides["stride_frequency"] = g.stride_frequency * math.sqrt(max(speed, 0.05 * g.speed) / g.speed)
        overrides["speed"] = speed
    return (replace(g, **overrides) if overrides else g), user_frequency


def _num_frames(duration: float, fps: float, route: Route) -> int:
    if not (duration > 0 and math.isfinite(duration)) or not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"duration and fps must be positive, got {duration}, {fps}")
    if not math.isfinite(route.turn_rate):
        raise ValueError(f"turn_rate must be finite, got {route.turn_rate}")
    n = int(round(duration * fps))
    if n < 1:
        raise ValueError(f"duration * fps gives no frames ({duration} s at {fps} Hz)")
    return n


def _start(start: Sequence[float]) -> np.ndarray:
    start_xz = np.asarray(start, dtype=np.float64)
    if start_xz.shape != (2,) or not np.all(np.isfinite(start_xz)):
        raise ValueError(f"start must be a ground position (x, z), got {start}")
    return start_xz


def _neutral(skeleton: Skeleton, parts: Mapping[str, Sequence[str]] | None,
             neutral: NeutralPose | np.ndarray | None) -> NeutralPose:
    if neutral is None:
        pose = neutral_pose(skeleton, parts)
    elif isinstance(neutral, NeutralPose):
        pose = neutral
    else:
        pose = NeutralPose(neutral)
    J = skeleton.num_joints
    if pose.rotations.shape != (J, 3, 3):
        raise ValueError(f"neutral must have shape ({J}, 3, 3), got {pose.rotations.shape}")
    return pose


@dataclass(frozen=True)
class _Variation:
    """The seeded variation of one motion: amplitudes, the tail's frequency and phase, the legs' phases."""

    amp: dict[str, float]
    tail_f: float
    tail_phase: float
    leg_phase: dict[str, float]

    @classmethod
    def draw(cls, g: GaitParameters, variation: float, rng: np.random.Generator) -> _Variation:
        def vary(x: float) -> float:
            return x * (1 + variation * rng.uniform(-1, 1))

        amp = {k: vary(getattr(g, k)) for k in ("bob", "pitch", "roll", "yaw", "spine_bend", "spine_flex",
                                                 "head_bob", "tail_wag", "step_height", "paw_fold")}
        tail_f = vary(g.tail_frequency)
        tail_phase = rng.uniform(0, 2 * np.pi)
        leg_phase = {leg: g.phases[leg] + 0.2 * variation * rng.uniform(-0.1, 0.1) for leg in LEG_PARTS}
        return cls(amp, tail_f, tail_phase, leg_phase)


@dataclass(frozen=True)
class _Geometry:
    """The neutral geometry (root heading 0, root at the origin). The body faces ``psi`` in that frame
    (MANN's dog faces -x of its hip frame: psi = pi); ``Bpsi`` turns the body frame (x forward, y up, z
    left) into it; ``ex, ey, ez`` are the body's axes; each leg joint's flexion axis points to the body's
    left (``flex_axes``), with its range where the pose has one (``flex_ranges``); ``N`` (J, 3, 3) are the
    neutral local rotations, ``P0`` and ``G0`` the neutral joint positions and global rotations."""

    N: np.ndarray
    P0: np.ndarray
    G0: np.ndarray
    psi: float
    Bpsi: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    ez: np.ndarray
    flex_axes: dict[int, np.ndarray]
    flex_ranges: dict[int, tuple[float, float]] | None
    leg_len: float
    height0: float

    @classmethod
    def of(cls, skeleton: Skeleton, pose: NeutralPose, parts_idx: Mapping[str, Sequence[int]],
           chains: Mapping[str, Any]) -> _Geometry:
        P0, G0 = _fk(skeleton, pose.rotations[None], np.zeros((1, 3)))
        P0, G0 = P0[0], G0[0]
        fwd = P0[parts_idx["head"][0]] - P0[0]
        psi = math.atan2(-fwd[2], fwd[0])
        Bpsi = _yaw(np.array(psi))
        ex, ey, ez = Bpsi @ np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), Bpsi @ np.array([0, 0, 1.0])
        flex_axes: dict[int, np.ndarray] = {}
        flex_ranges: dict[int, tuple[float, float]] | None = None if pose.flexion_axes is None else {}
        for ch in chains.values():
            for j in ch.joints:
                if pose.flexion_axes is None:
                    flex_axes[j] = ez
                    continue
                assert flex_ranges is not None and pose.flexion_ranges is not None
                a = G0[j] @ pose.flexion_axes[j]
                lo, hi = pose.flexion_ranges[j]
                if a @ ez < 0:
                    a, lo, hi = -a, -hi, -lo
                flex_axes[j] = a
                flex_ranges[j] = (lo, hi)
        tips = [chains[leg].points[-1] for leg in LEG_PARTS]
        leg_len = float(np.mean([
            sum(np.linalg.norm(P0[b] - P0[a]) for a, b in zip(c.points[:-1], c.points[1:], strict=True))
            for c in chains.values()
        ]))
        height0 = -P0[tips, 1].mean() - CROUCH * leg_len
        return cls(pose.rotations, P0, G0, psi, Bpsi, ex, ey, ez, flex_axes, flex_ranges, leg_len, height0)


def _body_motion(skeleton: Skeleton, g: GaitParameters, geo: _Geometry, parts_idx: Mapping[str, Sequence[int]],
                 v: _Variation, f: float, t: np.ndarray, path: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations ``(n, J, 3, 3)`` (legs neutral) and root translation ``(n, 3)``: the root travels
    along ``path`` (its own heading is the travel heading - psi) with its bob, pitch, roll and yaw; the
    spine, head and tail bend about body axes, the angle shared among the part's joints."""
    n, J = len(t), skeleton.num_joints
    N = geo.N
    amp, ex, ey, ez = v.amp, geo.ex, geo.ey, geo.ez
    phi = 2 * np.pi * f * t
    ground, travel = _root_path(t, *path)
    k = g.bob_per_stride
    height = geo.height0 + amp["bob"] * np.cos(k * phi)
    pitch = amp["pitch"] * np.sin(k * phi + 0.5 * np.pi)
    roll = amp["roll"] * np.sin(phi)
    yaw = amp["yaw"] * np.sin(phi)
    body = _yaw(travel - geo.psi + yaw) @ _axis_angle(ez, pitch) @ _axis_angle(ex, roll)  # (n, 3, 3)
    rots = np.broadcast_to(N, (n, J, 3, 3)).copy()
    rots[:, 0] = body @ N[0]
    root = np.stack([ground[:, 0], height, ground[:, 1]], axis=-1)
    G0 = geo.G0

    def bend(joints: Sequence[int], axis: np.ndarray, angle: np.ndarray) -> None:
        js = [j for j in joints if j != 0]
        for j in js:
            a = G0[skeleton.parents[j]].T @ axis  # body axis in the parent's neutral frame
            rots[:, j] = _axis_angle(a, angle / len(js)) @ rots[:, j]

    bend(parts_idx["spine"], ey, amp["spine_bend"] * np.sin(phi))
    bend(parts_idx["spine"], ez, amp["spine_flex"] * np.sin(phi + 0.5 * np.pi))
    bend(parts_idx["head"], ez, amp["head_bob"] * np.sin(k * phi))
    tail = list(parts_idx["tail"])
    for i, j in enumerate(tail):
        a_up = G0[skeleton.parents[j]].T @ ey
        a_lat = G0[skeleton.parents[j]].T @ ez
        wag = amp["tail_wag"] / len(tail) * np.sin(2 * np.pi * v.tail_f * t + v.tail_phase - 0.6 * i)
        # tail_raise > 0 lifts the tail: a rotation about -lateral turns a backward bone upward
        rots[:, j] = _axis_angle(a_up, wag) @ _axis_angle(a_lat, np.full(n, -g.tail_raise / len(tail))) @ rots[:, j]
    return rots, root


def _leg_angles(ch: Any, leg: str, g: GaitParameters, geo: _Geometry, v: _Variation, f: float, t: np.ndarray,
                path: tuple, P: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Flexion angles ``(n, m)`` of one leg's joints: stance on the planted footfall, swing along an arc to
    the next, the paw folding in swing (see the module docstring)."""
    P0, G0, Bpsi = geo.P0, geo.G0, geo.Bpsi
    duty = g.duty_factor
    base = ch.points[0]
    # the neutral chain's bone vectors in the body frame (x forward, y up, z left)
    W = np.diff(P0[list(ch.points)], axis=0) @ Bpsi  # rows: Bpsi^T w
    tip0 = P0[ch.points[-1]]
    u = f * t + v.leg_phase[leg]  # strides
    m = np.floor(u)
    frac = u - m
    # footfall m is planted where the neutral tip is under the body at mid-stance of stride m
    F0 = _footfall((m + duty / 2 - v.leg_phase[leg]) / f, tip0, path, geo.psi)
    F1 = _footfall((m + 1 + duty / 2 - v.leg_phase[leg]) / f, tip0, path, geo.psi)
    stance = frac < duty
    s = np.clip((frac - duty) / (1 - duty), 0, 1)
    w = 0.5 * (1 - np.cos(np.pi * s))
    # swing: from the lift-off point to the next footfall, smoothly in the body's ground frame
    rel0 = _ground_frame(F0, (m + duty - v.leg_phase[leg]) / f, path)
    rel1 = _ground_frame(F1, (m + 1 - v.leg_phase[leg]) / f, path)
    swing = _ground_frame(rel0 + (rel1 - rel0) * w[:, None], t, path, inverse=True)
    target = np.where(stance[:, None], F0, swing)
    target[:, 1] = np.where(stance, 0.0, v.amp["step_height"] * np.sin(np.pi * s))
    # in the neutral body frame of the chain: Q = G_parent(t) G0_parent^T, then Bpsi^T
    Q = G[:, ch.parent] @ G0[ch.parent].T
    local = np.einsum("tji,tj->ti", Q, target - P[:, base]) @ Bpsi
    front = leg.startswith("front")
    table = FRONT_LEG_STIFFNESS if front else HIND_LEG_STIFFNESS
    stiff = np.array([table[min(i, len(table) - 1)] for i in range(len(ch.joints))])
    # the paw (last bone) keeps its neutral angle to the body in stance and folds in swing: a front
    # paw back (carpus flexion), a hind paw forward (hock flexion)
    fold = np.where(stance, 0.0, (-1.0 if front else 1.0) * v.amp["paw_fold"] * np.sin(np.pi * s))
    paw_weight = np.where(stance, PAW_WEIGHT[0], PAW_WEIGHT[1])
    axes = np.array([geo.flex_axes[j] for j in ch.joints]) @ Bpsi  # body frame
    limits = _flexion_limits(W)
    if geo.flex_ranges is not None:
        limits = (np.array([geo.flex_ranges[j][0] for j in ch.joints]),
                  np.array([geo.flex_ranges[j][1] for j in ch.joints]))
    return _chain_ik(W, axes, local, stiff, fold, paw_weight, limits)


def _flexion_limits(W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Limits ``(lo, hi)`` (rad) of the flexion of each joint of a leg chain with neutral bones ``W (m, 3)``
    (body frame): the first joint swings by at most :data:`BASE_SWING`; a joint bent by at least
    :data:`STRAIGHT` in the neutral pose keeps its bend direction (it may straighten to within
    :data:`STRAIGHT` of straight and bend :data:`MAX_FLEXION` further); a nearly straight one turns by at most
    :data:`STRAIGHT_SWING` either way."""
    ang = np.arctan2(W[:, 0], -W[:, 1])  # from straight down, positive forward
    m = len(ang)
    lo, hi = np.full(m, -BASE_SWING), np.full(m, BASE_SWING)
    for k in range(1, m):
        beta = ang[k] - ang[k - 1]
        beta = (beta + np.pi) % (2 * np.pi) - np.pi
        if abs(beta) < STRAIGHT:
            lo[k], hi[k] = -STRAIGHT_SWING, STRAIGHT_SWING
        elif beta > 0:
            lo[k], hi[k] = -(beta - STRAIGHT), MAX_FLEXION
        else:
            lo[k], hi[k] = -MAX_FLEXION, -beta - STRAIGHT
    return lo, hi


def _chain_ik(
    W: np.ndarray,
    axes: np.ndarray,
    target: np.ndarray,
    stiffness: np.ndarray,
    paw_angle: np.ndarray,
    paw_weight: np.ndarray,
    limits: tuple[np.ndarray, np.ndarray],
    reg: float = 1e-3,
    iterations: int = 40,
) -> np.ndarray:
    """Flexion angles ``(T, m)`` of a leg chain (body frame: x forward, y up, z left).

    Joint ``i`` turns about ``axes[i]`` (its axis in the neutral pose; it moves with the joints above
    it) and bone ``i`` has the neutral vector ``W[i]``. Damped Gauss-Newton on the tip's (x, y) residual to
    ``target`` ``(T, 3)`` (relative to the chain's base), ``paw_weight (T,) * L`` times the residual of
    the last bone's sagittal angle to its neutral angle plus ``paw_angle (T,)``, and the penalty
    ``reg * L^2 * sum_i stiffness_i theta_i^2`` (``L``: the chain's length); each step is clipped to
    ``limits`` ``(lo (m,), hi (m,))`` and to 0.3 rad (projected Gauss-Newton). All frames at once.
    """
    m = W.shape[0]
    T = target.shape[0]
    L = float(np.sum(np.linalg.norm(W, axis=1)))
    lam = reg * L * L * np.asarray(stiffness, dtype=np.float64)
    kappa = np.asarray(paw_weight, dtype=np.float64) * L
    phi0 = math.atan2(W[-1, 0], -W[-1, 1])
    theta = np.zeros((T, m))
    for _ in range(iterations):
        D = np.broadcast_to(np.eye(3), (T, 3, 3))
        ax = np.empty((T, m, 3))
        bones = np.empty((T, m, 3))
        for i in range(m):
            ax[:, i] = D @ axes[i]
            D = D @ _axis_angle(axes[i], theta[:, i])
            bones[:, i] = D @ W[i]
        after = np.cumsum(bones[:, ::-1], axis=1)[:, ::-1]  # tip minus joint i
        Jt = np.cross(ax, after)[..., :2]  # (T, m, 2): d tip_xy / d theta_i
        r = bones.sum(1)[:, :2] - target[:, :2]
        d = bones[:, -1]
        g = np.stack([-d[:, 1], d[:, 0]], -1) / (d[:, 0] ** 2 + d[:, 1] ** 2)[:, None]
        Jp = kappa[:, None] * np.einsum("tmk,tk->tm", np.cross(ax, d[:, None, :])[..., :2], g)
        phi = np.arctan2(d[:, 0], -d[:, 1])
        rp = kappa * ((phi - phi0 - paw_angle + np.pi) % (2 * np.pi) - np.pi)
        A = np.einsum("tik,tjk->tij", Jt, Jt) + Jp[:, :, None] * Jp[:, None, :] + np.diag(lam)
        b = np.einsum("tik,tk->ti", Jt, r) + Jp * rp[:, None] + lam * theta
        step = np.clip(np.linalg.solve(A, b[..., None])[..., 0], -0.3, 0.3)
        theta = np.clip(theta - step, limits[0], limits[1])
    return theta
