"""Acclaim ASF (skeleton) / AMC (motion) reading, as used by the CMU motion-capture database.

Conventions chosen (documented because the format leaves room)
--------------------------------------------------------------
- **Lengths.** The ASF ``:units length`` value ``u`` is taken as the CMU convention "the file's lengths are
  inches times ``u``" (CMU files have ``u = 0.45``): metres = value / ``u`` * 0.0254. A femur of 7.41 file
  units is then 0.418 m and subject 35's hips stand about 1 m high. ``length_scale=`` overrides it
  (metres per file unit).
- **Angles.** Degrees unless the ASF says ``angle rad`` (or the AMC ``:RADIANS``).
- **Rotations.** A bone's ``axis a b c XYZ`` gives its frame ``C`` with the rotations applied in the order
  written (``XYZ``: first X, then Y, then Z, i.e. ``C = Rz(c) Ry(b) Rx(a)``). The dof values of a frame give
  ``M`` the same way (in the order the ``dof`` line lists them). The bone's rotation relative to its parent
  is ``L = C M C^-1``; the root's is ``C_root M_root C_root^-1`` with ``C_root`` from ``orientation``.
- **Joints.** The skeleton has one joint per bone, placed at the bone's *start* (its parent's end) and
  carrying the bone's rotation, plus the root first; a joint's offset is its parent bone's vector
  ``length * direction`` (zero for the root's children), and every leaf bone ends in an end site.
  Joints are ordered depth first along ``:hierarchy``. With zero dofs every local rotation is the identity,
  so the rest pose is the ASF's.
- **Root.** ``root_translation = position + (TX, TY, TZ)`` in metres. The skeleton's channel layout says
  which joints carry rotations (``Zrotation Yrotation Xrotation`` for every bone with dofs, none otherwise;
  the root also ``X/Y/Zposition``), so that :func:`skeleton.write_bvh` can write the motion (converted).
- **Raw channels.** :func:`read_amc_channels` returns the AMC numbers as a matrix in ASF bone order
  (root's ``order`` first, then each bone of ``:bonedata`` in file order with its dofs in ``dof`` order):
  the layout of GPmat's ``acclaimLoadChannels`` and of ``cmu35WalkJog.mat``.

Errors raise :class:`skeleton.errors.AcclaimError` naming the file and line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
import torch

from .errors import AcclaimError
from .rotations import axis_rotation
from .skeleton import Motion, Skeleton

__all__ = ["read_asf_amc", "read_asf", "read_amc_channels", "AcclaimSkeleton", "INCH"]

INCH = 0.0254  # metres
_DOFS = ("tx", "ty", "tz", "rx", "ry", "rz", "l")


@dataclass(frozen=True)
class AcclaimSkeleton:
    """An ASF file, parsed.

    Attributes
    ----------
    bones
        Bone names in ``:bonedata`` order (without the root).
    direction
        ``(B, 3)`` unit directions (global rest frame).
    length
        ``(B,)`` lengths in file units.
    axis
        ``(B, 3)`` axis angles in the file's angle unit, and ``axis_order`` their order per bone.
    dof
        Per bone, its dof names in ``dof`` order (``"rx"``, ...).
    root_order
        The root's channel order, e.g. ``("tx", "ty", "tz", "rx", "ry", "rz")``.
    root_axis, root_position, root_orientation
        The root's orientation order, rest position (file units) and orientation (angles).
    children
        Per name (``"root"`` and bones), its children in ``:hierarchy`` order.
    length_unit, degrees
        ``:units length`` and whether angles are degrees.
    path, lines
        The file read, and the 1-based lines where items were given (``"units"``, ``"bone:<name>"``,
        ``"dof:<name>"``, ``"hierarchy:<name>"``, ``"end"``), so that errors found later name the line.
    """

    bones: tuple[str, ...]
    direction: np.ndarray
    length: np.ndarray
    axis: np.ndarray
    axis_order: tuple[str, ...]
    dof: tuple[tuple[str, ...], ...]
    root_order: tuple[str, ...]
    root_axis: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    children: dict[str, tuple[str, ...]]
    length_unit: float
    degrees: bool
    path: str | None = field(default=None, compare=False)
    lines: dict[str, int] = field(default_factory=dict, compare=False, repr=False)

    def error(self, message: str, item: str | None = None) -> AcclaimError:
        """An :class:`AcclaimError` naming this ASF file and the line of ``item`` (see :attr:`lines`)."""
        return AcclaimError(message, self.path, self.lines.get(item, self.lines.get("end")) if item else
                            self.lines.get("end"))

    @property
    def channel_labels(self) -> tuple[str, ...]:
        """Labels ``"bone.dof"`` of the raw channel columns in ASF bone order."""
        out = [f"root.{c.upper()}" for c in self.root_order]
        for b, d in zip(self.bones, self.dof, strict=True):
            out.extend(f"{b}.{c}" for c in d)
        return tuple(out)


def _floats(toks: list[str], n: int, what: str, err, line: int) -> list[float]:
    if len(toks) != n:
        raise err(f"{what}: expected {n} numbers, got {len(toks)}", line)
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        raise err(f"{what}: expected numbers, got {' '.join(toks)!r}", line) from None
    if not all(np.isfinite(vals)):
        raise err(f"{what}: values are not finite", line)
    return vals


def _bad_byte_line(path: Path, exc: UnicodeDecodeError) -> int:
    return path.read_bytes()[: exc.start].count(b"\n") + 1


def _order(tok: str, err, line: int) -> str:
    o = tok.upper()
    if len(o) != 3 or sorted(o) != ["X", "Y", "Z"]:
        raise err(f"rotation order must be a permutation of XYZ, got {tok!r}", line)
    return o


def read_asf(path: str | PathLike[str]) -> AcclaimSkeleton:
    """Parse an ASF file (see the module notes for the conventions)."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8", errors="strict").split("\n")
    except UnicodeDecodeError as exc:
        raise AcclaimError(f"not UTF-8 text ({exc.reason})", str(p), _bad_byte_line(p, exc)) from None
    st = _AsfParser(p, {"end": max(1, len(lines) - (lines[-1] == "" if lines else 0))})
    handlers = {"units": st.units, "root": st.root, "bonedata": st.bonedata, "hierarchy": st.hierarchy}
    section = None
    for ln, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        toks = line.split()
        if toks[0].startswith(":"):
            if st.cur is not None:
                raise st.err(f"bone {st.cur.get('name')!r} not closed with 'end' before {toks[0]}", ln)
            section = toks[0][1:].lower()
            st.seen_sections.add(section)
            continue
        handler = handlers.get(section or "")
        if handler is not None:
            handler(toks[0].lower(), toks, line, ln)
    if st.cur is not None:
        raise st.err(f"bone {st.cur.get('name')!r} not closed (truncated?)", len(lines))
    return st.finish()


@dataclass
class _AsfParser:
    """The state of :func:`read_asf` while it reads the lines, with one method per section."""

    path: Path
    where: dict[str, int]
    length_unit: float = 1.0
    degrees: bool = True
    root_order: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")
    root_axis: str = "XYZ"
    root_pos: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    root_ori: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    bones: list[dict] = field(default_factory=list)
    cur: dict | None = None
    children: dict[str, tuple[str, ...]] = field(default_factory=dict)
    in_hier: bool = False
    seen_sections: set[str] = field(default_factory=set)

    def err(self, msg: str, line: int | None = None) -> AcclaimError:
        return AcclaimError(msg, str(self.path), line)

    def units(self, key: str, toks: list[str], line: str, ln: int) -> None:
        if key == "length":
            self.length_unit = _floats(toks[1:], 1, "units length", self.err, ln)[0]
            if not self.length_unit > 0 or not np.isfinite(INCH / self.length_unit):
                raise self.err(f"units length must be a positive number (not tiny), got {toks[1]!r}", ln)
            self.where["units"] = ln
        elif key == "angle":
            if len(toks) != 2 or toks[1].lower() not in ("deg", "rad"):
                raise self.err(f"units angle must be 'deg' or 'rad', got {line!r}", ln)
            self.degrees = toks[1].lower() == "deg"

    def root(self, key: str, toks: list[str], line: str, ln: int) -> None:
        if key == "order":
            ro = tuple(t.lower() for t in toks[1:])
            if any(t not in _DOFS[:6] for t in ro) or len(set(ro)) != len(ro):
                raise self.err(f"root order must list distinct TX TY TZ RX RY RZ, got {' '.join(toks[1:])!r}", ln)
            self.root_order = ro
        elif key == "axis":
            if len(toks) != 2:
                raise self.err("root axis: expected one rotation order", ln)
            self.root_axis = _order(toks[1], self.err, ln)
        elif key == "position":
            self.root_pos = _floats(toks[1:], 3, "root position", self.err, ln)
        elif key == "orientation":
            self.root_ori = _floats(toks[1:], 3, "root orientation", self.err, ln)

    def bonedata(self, key: str, toks: list[str], line: str, ln: int) -> None:
        if key == "begin":
            if self.cur is not None:
                raise self.err("'begin' inside a bone", ln)
            self.cur = {"line": ln, "dof": (), "axis": [0.0, 0.0, 0.0], "order": "XYZ"}
        elif key == "end":
            if self.cur is None:
                raise self.err("'end' without 'begin'", ln)
            for need in ("name", "direction", "length"):
                if need not in self.cur:
                    raise self.err(f"bone starting on line {self.cur['line']} has no {need}", ln)
            self.bones.append(self.cur)
            self.cur = None
        elif self.cur is None:
            raise self.err(f"unexpected {toks[0]!r} outside a bone", ln)
        else:
            self._bone_field(self.cur, key, toks, ln)

    def _bone_field(self, cur: dict, key: str, toks: list[str], ln: int) -> None:
        if key == "name":
            if len(toks) != 2:
                raise self.err("bone name: expected one name", ln)
            if toks[1] == "root" or any(b["name"] == toks[1] for b in self.bones):
                raise self.err(f"duplicate bone name {toks[1]!r}", ln)
            cur["name"] = toks[1]
            self.where[f"bone:{toks[1]}"] = ln
        elif key == "direction":
            d = np.array(_floats(toks[1:], 3, "direction", self.err, ln))
            n = np.linalg.norm(d)
            cur["direction"] = d / n if n > 0 else d
        elif key == "length":
            cur["length"] = _floats(toks[1:], 1, "length", self.err, ln)[0]
            if cur["length"] < 0:
                raise self.err(f"bone length must be >= 0, got {toks[1]!r}", ln)
        elif key == "axis":
            cur["axis"] = _floats(toks[1:4], 3, "axis", self.err, ln)
            if len(toks) != 5:
                raise self.err("axis: expected three angles and an order", ln)
            cur["order"] = _order(toks[4], self.err, ln)
        elif key == "dof":
            dof = tuple(t.lower() for t in toks[1:])
            if any(t not in _DOFS for t in dof) or len(set(dof)) != len(dof):
                raise self.err(f"dof must list distinct rx ry rz tx ty tz l, got {' '.join(toks[1:])!r}", ln)
            cur["dof"] = dof
            cur["dof_line"] = ln
        # id, limits (and their continuation lines), bodymass, cofmass: not needed

    def hierarchy(self, key: str, toks: list[str], line: str, ln: int) -> None:
        if key == "begin":
            self.in_hier = True
        elif key == "end":
            self.in_hier = False
        elif self.in_hier:
            if toks[0] in self.children:
                raise self.err(f"{toks[0]!r} listed twice in :hierarchy", ln)
            self.children[toks[0]] = tuple(toks[1:])
            self.where[f"hierarchy:{toks[0]}"] = ln

    def finish(self) -> AcclaimSkeleton:
        """The skeleton read, after the checks that need the whole file."""
        where, bones = self.where, self.bones
        if "hierarchy" not in self.seen_sections or "bonedata" not in self.seen_sections:
            raise self.err("missing :bonedata or :hierarchy section", where["end"])
        names = [b["name"] for b in bones]
        known = set(names) | {"root"}
        for par, kids in self.children.items():
            for nm in (par, *kids):
                if nm not in known:
                    raise self.err(f":hierarchy names an unknown bone {nm!r}", where[f"hierarchy:{par}"])
        for b in bones:
            if "dof_line" in b:
                where[f"dof:{b['name']}"] = b["dof_line"]
        return AcclaimSkeleton(
            bones=tuple(names),
            direction=np.array([b["direction"] for b in bones]).reshape(-1, 3),
            length=np.array([b["length"] for b in bones], dtype=np.float64),
            axis=np.array([b["axis"] for b in bones], dtype=np.float64).reshape(-1, 3),
            axis_order=tuple(b["order"] for b in bones),
            dof=tuple(b["dof"] for b in bones),
            root_order=self.root_order,
            root_axis=self.root_axis,
            root_position=np.array(self.root_pos),
            root_orientation=np.array(self.root_ori),
            children=self.children,
            length_unit=self.length_unit,
            degrees=self.degrees,
            path=str(self.path),
            lines=where,
        )


def _read_amc(path: Path, asf: AcclaimSkeleton) -> tuple[np.ndarray, bool, list[int]]:
    """Raw AMC channels ``(T, C)`` in ASF bone order, whether the AMC declared degrees, and the line of
    every frame's number."""
    try:
        lines = path.read_text(encoding="utf-8", errors="strict").split("\n")
    except UnicodeDecodeError as exc:
        raise AcclaimError(f"not UTF-8 text ({exc.reason})", str(path), _bad_byte_line(path, exc)) from None
    st = _AmcParser(path, asf)
    for ln, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            if line.upper() == ":RADIANS":
                st.degrees = False
            elif line.upper() == ":DEGREES":
                st.degrees = True
            continue
        toks = line.split()
        if len(toks) == 1 and toks[0].isascii() and toks[0].isdigit():
            st.new_frame(int(toks[0]), ln)
        else:
            st.bone(toks, ln)
    st.close(len(lines))
    if not st.frames:
        raise st.err("no frames", max(1, len(lines)))
    return np.stack(st.frames), st.degrees, st.frame_lines


class _AmcParser:
    """The frames of an AMC file read so far (the last one being filled) and the columns of each bone."""

    def __init__(self, path: Path, asf: AcclaimSkeleton) -> None:
        self.path, self.asf = path, asf
        self.width = {"root": len(asf.root_order)}
        self.start = {"root": 0}
        col = len(asf.root_order)
        for b, d in zip(asf.bones, asf.dof, strict=True):
            self.start[b], self.width[b] = col, len(d)
            col += len(d)
        self.C = col
        self.frames: list[np.ndarray] = []
        self.frame_lines: list[int] = []
        self.filled: np.ndarray | None = None
        self.degrees = asf.degrees
        self.frame_line = 0
        self.expected_frame: int | None = None

    def err(self, msg: str, line: int | None = None) -> AcclaimError:
        return AcclaimError(msg, str(self.path), line)

    def close(self, ln: int) -> None:
        """The frame being filled must have every channel."""
        if self.filled is not None and not self.filled.all():
            missing = [lbl for lbl, f in zip(self.asf.channel_labels, self.filled, strict=True) if not f]
            raise self.err(f"frame starting on line {self.frame_line} lacks {missing[0].split('.')[0]!r}", ln)

    def new_frame(self, k: int, ln: int) -> None:
        self.close(ln)
        if self.expected_frame is not None and k != self.expected_frame:
            raise self.err(f"frame {k} follows frame {self.expected_frame - 1}: frames must be consecutive", ln)
        self.expected_frame = k + 1
        self.frames.append(np.zeros(self.C))
        self.frame_lines.append(ln)
        self.filled = np.zeros(self.C, dtype=bool)
        self.frame_line = ln

    def bone(self, toks: list[str], ln: int) -> None:
        if self.filled is None:
            raise self.err(f"{toks[0]!r} before the first frame number", ln)
        bone = toks[0]
        if bone not in self.width:
            raise self.err(f"unknown bone {bone!r}", ln)
        w = self.width[bone]
        vals = _floats(toks[1:], w, f"bone {bone!r}", self.err, ln)
        s = self.start[bone]
        if self.filled[s : s + w].any():
            raise self.err(f"bone {bone!r} given twice in one frame", ln)
        self.frames[-1][s : s + w] = vals
        self.filled[s : s + w] = True


def read_amc_channels(
    asf_path: str | PathLike[str], amc_path: str | PathLike[str]
) -> tuple[np.ndarray, tuple[str, ...]]:
    """The raw AMC channel matrix in ASF bone order.

    Returns
    -------
    values : np.ndarray
        ``(T, C)`` exactly as in the file (file length units, file angle unit, usually degrees); for CMU
        ``C = 62``.
    labels : tuple of str
        ``C`` labels ``"bone.dof"`` (``"root.TX"``, ``"lfemur.rx"``, ...).
    """
    asf = read_asf(asf_path)
    values, _, _ = _read_amc(Path(amc_path), asf)
    return values, asf.channel_labels


def _rot(angles: np.ndarray, order: str) -> np.ndarray:
    """Rotation applying ``angles[..., k]`` (radians) about ``order[k]`` first to last:
    ``R_last @ ... @ R_first`` (``order`` may have 1-3 distinct axes)."""
    a = torch.from_numpy(np.asarray(angles, dtype=np.float64))
    with torch.no_grad():
        R = torch.eye(3, dtype=torch.float64).expand(a.shape[:-1] + (3, 3))
        for k, axis in enumerate(order):
            R = axis_rotation(axis, a[..., k]) @ R
    return R.numpy()


def read_asf_amc(
    asf_path: str | PathLike[str],
    amc_path: str | PathLike[str],
    fps: float = 120.0,
    length_scale: float | None = None,
) -> Motion:
    """Read an Acclaim skeleton and motion (CMU mocap) as a :class:`Motion` in metres.

    Parameters
    ----------
    asf_path, amc_path
        The files.
    fps
        Frame rate (AMC does not store it; CMU captures at 120 fps).
    length_scale
        Metres per file length unit; default ``0.0254 / (ASF :units length)`` (see the module notes).

    Returns
    -------
    Motion
        ``rotations (T, J, 3, 3)`` with ``J = 1 + bones``, ``root_translation (T, 3)`` metres;
        ``channel_values`` is ``None`` (use :func:`read_amc_channels` for the raw numbers).
    """
    asf = read_asf(asf_path)
    amc = Path(amc_path)
    values, degrees, frame_lines = _read_amc(amc, asf)
    scale = INCH / asf.length_unit if length_scale is None else float(length_scale)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"length_scale must be a positive finite number of metres per unit, got {length_scale}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.floating, np.integer)) or not (
            np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")
    order, parent_of = _joint_order(asf)
    skeleton = _skeleton(asf, order, parent_of, scale)
    root_trans = np.broadcast_to(asf.root_position * scale, (values.shape[0], 3)).copy()
    for col, c in enumerate(asf.root_order):
        if c.startswith("t"):
            with np.errstate(over="ignore"):  # an overflow is refused just below, naming the frame
                root_trans[:, "xyz".index(c[1])] += values[:, col] * scale
    bad = ~np.isfinite(root_trans).all(axis=1)
    if bad.any():
        f = int(np.flatnonzero(bad)[0])
        raise AcclaimError("the root position overflows once converted to metres", str(amc), frame_lines[f])
    rotations = _rotations(asf, values, {nm: i for i, nm in enumerate(order)}, degrees)
    try:
        return Motion(skeleton, rotations, root_trans, None, fps, amc.stem)
    except ValueError as exc:
        raise AcclaimError(f"invalid motion: {exc}", str(amc), frame_lines[0]) from None


def _joint_order(asf: AcclaimSkeleton) -> tuple[list[str], dict[str, str]]:
    """The joints, root then bones depth first along :hierarchy, and each bone's parent."""
    order: list[str] = []
    parent_of: dict[str, str] = {}
    stack = ["root"]
    seen = set()
    while stack:
        nm = stack.pop()
        if nm in seen:
            raise asf.error(f":hierarchy has a cycle through {nm!r}", f"hierarchy:{nm}")
        seen.add(nm)
        order.append(nm)
        kids = asf.children.get(nm, ())
        for k in kids:
            if k in parent_of:
                raise asf.error(f"bone {k!r} has two parents in :hierarchy", f"hierarchy:{nm}")
            parent_of[k] = nm
        stack.extend(reversed(kids))
    missing = [b for b in asf.bones if b not in seen]
    if missing:
        raise asf.error(f"bones not reachable from the root in :hierarchy: {missing[:5]}", f"bone:{missing[0]}")
    return order, parent_of


def _skeleton(asf: AcclaimSkeleton, order: list[str], parent_of: dict[str, str], scale: float) -> Skeleton:
    """The skeleton in metres: a joint's offset is its parent bone's vector, leaves end in end sites."""
    bi = {b: i for i, b in enumerate(asf.bones)}
    jidx = {nm: i for i, nm in enumerate(order)}
    vec = {b: asf.length[bi[b]] * asf.direction[bi[b]] * scale for b in asf.bones}
    parents = np.array([-1] + [jidx[parent_of[nm]] for nm in order[1:]])
    offsets = np.zeros((len(order), 3))
    offsets[0] = asf.root_position * scale
    for nm in order[1:]:
        par = parent_of[nm]
        offsets[jidx[nm]] = 0.0 if par == "root" else vec[par]
    leaves = [nm for nm in order[1:] if not asf.children.get(nm)]
    esp = np.array([jidx[nm] for nm in leaves], dtype=np.int64)
    eso = np.array([vec[nm] for nm in leaves]).reshape(-1, 3)
    rot_ch = ("Zrotation", "Yrotation", "Xrotation")
    channels: list[tuple[str, ...]] = [("Xposition", "Yposition", "Zposition") + rot_ch]
    for nm in order[1:]:
        channels.append(rot_ch if any(d.startswith("r") for d in asf.dof[bi[nm]]) else ())
    if not np.isfinite(offsets).all() or not np.isfinite(eso).all():
        raise asf.error("a bone vector overflows once converted to metres", "units")
    try:
        return Skeleton(tuple(order), parents, offsets, tuple(channels), esp, eso)
    except ValueError as exc:
        raise asf.error(f"invalid skeleton: {exc}") from None


def _rotations(asf: AcclaimSkeleton, values: np.ndarray, jidx: dict[str, int], degrees: bool) -> np.ndarray:
    """Local rotations ``(T, J, 3, 3)`` from the raw AMC channels: ``C M C^T`` per bone (``C`` its ASF axis)."""
    T, J = values.shape[0], len(jidx)
    conv = np.pi / 180.0 if degrees else 1.0
    ang_conv = np.pi / 180.0 if asf.degrees else 1.0
    bi = {b: i for i, b in enumerate(asf.bones)}
    rotations = np.empty((T, J, 3, 3))
    rot_cols = [(k, c) for k, c in enumerate(asf.root_order) if c.startswith("r")]
    C0 = _rot(asf.root_orientation * ang_conv, asf.root_axis)
    if rot_cols:
        M = _rot(values[:, [k for k, _ in rot_cols]] * conv, "".join(c[1] for _, c in rot_cols).upper())
    else:
        M = np.broadcast_to(np.eye(3), (T, 3, 3))
    rotations[:, 0] = C0 @ M @ C0.T
    start = len(asf.root_order)
    for b, d in zip(asf.bones, asf.dof, strict=True):
        j = jidx[b]
        rcols = [(start + k, c) for k, c in enumerate(d) if c.startswith("r")]
        if any(not c.startswith("r") for c in d):
            raise asf.error(f"bone {b!r}: translation/length dofs are not supported", f"dof:{b}")
        start += len(d)
        if not rcols:
            rotations[:, j] = np.eye(3)
            continue
        Cb = _rot(asf.axis[bi[b]] * ang_conv, asf.axis_order[bi[b]])
        M = _rot(values[:, [k for k, _ in rcols]] * conv, "".join(c[1] for _, c in rcols).upper())
        rotations[:, j] = Cb @ M @ Cb.T
    return rotations
