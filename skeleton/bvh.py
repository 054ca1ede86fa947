"""BVH (Biovision hierarchy) reading and writing.

Conventions (see also :mod:`skeleton.skeleton`)
-----------------------------------------------
- BVH has no unit field: the caller declares the file's length unit (``unit="cm"`` for MANN) and every
  length is converted to metres.
- Rotation channels compose in channel order, intrinsic: ``Zrotation Xrotation Yrotation`` gives
  ``R = Rz @ Rx @ Ry``. Angles are degrees in the file. Any order, and joints with 0-3 rotation channels
  and 0-3 position channels, are accepted.
- Position channels *replace* the joint's ``OFFSET``: the root's position channels are the root's
  position (its ``OFFSET`` is not added; the MANN convention, confirmed by the MANN npz oracle), and a
  non-root joint's position channels are its local translation. An axis without a position channel takes
  the ``OFFSET``'s component (a root without position channels sits at its ``OFFSET``).
- Joints are numbered in file order (depth first, parents before children); end sites likewise.
- The raw channel values are kept in ``Motion.channel_values`` so that :func:`write_bvh` reproduces the
  numbers read; numbers are written with 15 significant digits, which prints any value read from a file
  with up to 15 significant digits exactly as it was.

Any problem in a file raises :class:`skeleton.errors.BVHError` (a ``ValueError``) naming the file and the
line; nothing is partly returned.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Iterable
from itertools import chain
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._atomic import atomic_write
from .errors import BVHError
from .rotations import matrix_to_euler
from .skeleton import CHANNEL_NAMES, Motion, Skeleton

__all__ = ["read_bvh", "write_bvh", "parse_bvh", "format_bvh", "UNITS", "unit_scale"]

#: Metres per unit for the unit names accepted by ``unit=``.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "inch": 0.0254, "ft": 0.3048}

_CANON = {c.lower(): c for c in CHANNEL_NAMES}
_KEYWORDS = {"HIERARCHY", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "{", "}", "MOTION"}


def unit_scale(unit: str | float) -> float:
    """Metres per file unit: a name from :data:`UNITS` or a positive number."""
    if isinstance(unit, str):
        try:
            return UNITS[unit.strip().lower()]
        except KeyError:
            raise ValueError(f"unknown unit {unit!r}; expected one of {sorted(UNITS)} or metres per unit") from None
    scale = float(unit)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"unit scale must be a positive number of metres per unit, got {unit!r}")
    return scale


# ---------------------------------------------------------------------------------------------- reading
class _Node:
    __slots__ = ("name", "parent", "line", "offset", "channels", "is_site")

    def __init__(self, name: str, parent: int, line: int, is_site: bool):
        self.name = name
        self.parent = parent
        self.line = line
        self.offset: list[float] | None = None
        self.channels: tuple[str, ...] | None = None
        self.is_site = is_site


def _number(tok: str, line: int, what: str, err) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise err(f"{what}: expected a number, got {tok!r}", line) from None
    if not np.isfinite(v):
        raise err(f"{what}: value {tok!r} is not finite", line)
    return v


def _parse_hierarchy(text: str, err) -> tuple[list[_Node], int]:
    """Parse the HIERARCHY section (the text before the MOTION line). Returns nodes and the last line."""
    hp = _HierarchyParser(text, err)
    hp.expect("HIERARCHY")
    t, ln = hp.take("'ROOT'")
    if t != "ROOT":
        raise err(f"expected 'ROOT', got {t!r}", ln)
    hp.stack.append(hp.new_joint(-1))
    handlers = {"OFFSET": hp.offset, "CHANNELS": hp.channels, "JOINT": hp.joint, "End": hp.end_site,
                "}": hp.close}
    while hp.stack:
        top = hp.nodes[hp.stack[-1]]
        t, ln = hp.take("'}'" if top.is_site else "OFFSET, CHANNELS, JOINT, End Site or '}'")
        handler = handlers.get(t)
        if handler is not None:
            handler(top, ln)
        elif t == "ROOT":
            raise err("ROOT inside another joint (missing '}'?)", ln)
        else:
            raise err(f"unexpected {t!r} in {top.name!r}", ln)
    if hp.pos < len(hp.toks):
        t, ln = hp.toks[hp.pos]
        if t == "ROOT":
            raise err("a second ROOT: only one skeleton per file is supported", ln)
        raise err(f"unexpected {t!r} after the hierarchy", ln)
    return hp.nodes, hp.last_line


class _HierarchyParser:
    """The tokens of a HIERARCHY section and the joints read so far (``stack``: the open ones), with one
    method per keyword."""

    def __init__(self, text: str, err: Any) -> None:
        self.err = err
        self.toks: list[tuple[str, int]] = []
        self.last_line = 1
        for ln, line in enumerate(text.split("\n"), start=1):
            for t in line.split():
                self.toks.append((t, ln))
            if line.strip():
                self.last_line = ln
        self.pos = 0
        self.nodes: list[_Node] = []
        self.names: dict[str, int] = {}
        self.stack: list[int] = []

    def take(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.toks):
            raise self.err(f"hierarchy ends early (truncated?): expected {what}", self.last_line)
        t = self.toks[self.pos]
        self.pos += 1
        return t

    def expect(self, word: str) -> int:
        t, ln = self.take(repr(word))
        if t != word:
            raise self.err(f"expected {word!r}, got {t!r}", ln)
        return ln

    def new_joint(self, parent: int) -> int:
        name, ln = self.take("a joint name")
        if name in _KEYWORDS:
            raise self.err(f"expected a joint name, got the keyword {name!r}", ln)
        if name in self.names:
            raise self.err(f"duplicate joint name {name!r} (first defined on line {self.nodes[self.names[name]].line})", ln)
        self.names[name] = len(self.nodes)
        self.nodes.append(_Node(name, parent, ln, False))
        self.expect("{")
        return len(self.nodes) - 1

    def offset(self, top: _Node, ln: int) -> None:
        if top.offset is not None:
            raise self.err(f"second OFFSET in {'the end site of ' if top.is_site else ''}{top.name!r}", ln)
        vals = []
        for _ in range(3):
            v, vln = self.take("three OFFSET numbers")
            vals.append(_number(v, vln, f"OFFSET of {top.name!r}", self.err))
        top.offset = vals

    def channels(self, top: _Node, ln: int) -> None:
        err = self.err
        if top.is_site:
            raise err(f"an End Site (under {top.name!r}) cannot have CHANNELS", ln)
        if top.channels is not None:
            raise err(f"second CHANNELS in {top.name!r}", ln)
        c, cln = self.take("the number of channels")
        try:
            count = int(c)
        except ValueError:
            raise err(f"CHANNELS of {top.name!r}: expected a channel count, got {c!r}", cln) from None
        if not 0 <= count <= 6:
            raise err(f"CHANNELS of {top.name!r}: count must be 0..6, got {count}", cln)
        chans: list[str] = []
        for _ in range(count):
            c, cln = self.take(f"{count} channel names")
            canon = _CANON.get(c.lower())
            if canon is None:
                raise err(f"unknown channel name {c!r} in {top.name!r}; expected one of {CHANNEL_NAMES}", cln)
            if canon in chans:
                raise err(f"channel {canon!r} repeated in {top.name!r}", cln)
            chans.append(canon)
        top.channels = tuple(chans)

    def joint(self, top: _Node, ln: int) -> None:
        if top.is_site:
            raise self.err(f"an End Site (under {top.name!r}) cannot have child joints", ln)
        if top.offset is None or top.channels is None:
            raise self.err(f"JOINT inside {top.name!r} before its OFFSET and CHANNELS", ln)
        self.stack.append(self.new_joint(self.stack[-1]))

    def end_site(self, top: _Node, ln: int) -> None:
        self.expect("Site")
        if top.is_site:
            raise self.err(f"an End Site (under {top.name!r}) cannot have an End Site", ln)
        if top.offset is None or top.channels is None:
            raise self.err(f"End Site inside {top.name!r} before its OFFSET and CHANNELS", ln)
        self.nodes.append(_Node(top.name, self.stack[-1], ln, True))
        self.expect("{")
        self.stack.append(len(self.nodes) - 1)

    def close(self, top: _Node, ln: int) -> None:
        if top.offset is None:
            raise self.err(f"{'the End Site of ' if top.is_site else 'joint '}{top.name!r} has no OFFSET", ln)
        if not top.is_site and top.channels is None:
            raise self.err(f"joint {top.name!r} has no CHANNELS", ln)
        self.stack.pop()


def _build_skeleton(nodes: list[_Node], scale: float, err, line: int) -> Skeleton:
    joints = [k for k, nd in enumerate(nodes) if not nd.is_site]
    new_index = {k: i for i, k in enumerate(joints)}
    names = tuple(nodes[k].name for k in joints)
    parents = np.array([-1 if nodes[k].parent < 0 else new_index[nodes[k].parent] for k in joints])
    offsets = np.array([nodes[k].offset for k in joints], dtype=np.float64) * scale
    channels = tuple(nodes[k].channels or () for k in joints)  # a joint always has CHANNELS (checked above)
    sites = [nd for nd in nodes if nd.is_site]
    esp = np.array([new_index[nd.parent] for nd in sites], dtype=np.int64)
    eso = np.array([nd.offset for nd in sites], dtype=np.float64).reshape(-1, 3) * scale
    try:
        return Skeleton(names, parents, offsets, channels, esp, eso)
    except ValueError as exc:  # e.g. an offset that overflows once scaled
        raise err(f"invalid skeleton: {exc}", line) from None


def _euler_matrix_np(angles: np.ndarray, order: str) -> np.ndarray:
    """numpy twin of :func:`skeleton.rotations.euler_to_matrix` for the readers (no autograd needed;
    numpy stays single-threaded, which is much faster than torch on a busy machine). The product of the
    three axis rotations is formed entry by entry, skipping their zeros and ones."""
    a_first = np.ascontiguousarray(np.moveaxis(angles, -1, 0))  # (3, ...): contiguous per angle
    c, s = np.cos(a_first), np.sin(a_first)

    def axis_matrix(k: int, axis: str) -> list[list]:
        i = "XYZ".index(axis)
        a, b = (i + 1) % 3, (i + 2) % 3
        m: list[list] = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]
        m[i][i] = 1
        m[a][a] = m[b][b] = c[k]
        m[a][b] = -s[k]
        m[b][a] = s[k]
        return m

    def mul(P: list[list], Q: list[list]) -> list[list]:
        out: list[list] = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]
        for r in range(3):
            for col in range(3):
                acc = 0
                for k in range(3):
                    p, q = P[r][k], Q[k][col]
                    if isinstance(p, int) and p == 0 or isinstance(q, int) and q == 0:
                        continue
                    term = q if (isinstance(p, int) and p == 1) else p if (isinstance(q, int) and q == 1) else p * q
                    acc = term if (isinstance(acc, int) and acc == 0) else acc + term
                out[r][col] = acc
        return out

    R = axis_matrix(0, order[0])
    for k in (1, 2):
        R = mul(R, axis_matrix(k, order[k]))
    shape = angles.shape[:-1]
    flat = [np.broadcast_to(np.asarray(R[r][col], dtype=np.float64), shape) for r in range(3) for col in range(3)]
    return np.stack(flat, axis=-1).reshape(shape + (3, 3))


def _channel_columns(skeleton: Skeleton) -> list[tuple[int, str, int]]:
    """``(joint, channel, column)`` for every channel, in file order."""
    out = []
    col = 0
    for j, chs in enumerate(skeleton.channels):
        for c in chs:
            out.append((j, c, col))
            col += 1
    return out


def _motion_from_channels(
    skeleton: Skeleton, values: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Rotations ``(T, J, 3, 3)``, root translation ``(T, 3)`` and joint translations from raw channels."""
    T, J = values.shape[0], skeleton.num_joints
    angles = np.zeros((T, J, 3))
    trans = np.broadcast_to(skeleton.offsets, (T, J, 3)).copy()
    for j, c, col in _channel_columns(skeleton):
        if c.endswith("rotation"):
            angles[:, j, skeleton.euler_order(j).index(c[0])] = values[:, col]
        else:
            trans[:, j, "XYZ".index(c[0])] = values[:, col] * scale
    rot = np.empty((T, J, 3, 3))
    by_order: dict[str, list[int]] = {}
    for j in range(J):
        by_order.setdefault(skeleton.euler_order(j), []).append(j)
    for order, js in by_order.items():
        rot[:, js] = _euler_matrix_np(np.deg2rad(angles[:, js]), order)
    mask = skeleton.translating.copy()
    mask[0] = False
    return rot, trans[:, 0].copy(), (trans if mask.any() else None)


def _next_line(data: bytes, start: int) -> tuple[bytes, int]:
    end = data.find(b"\n", start)
    if end < 0:
        return data[start:], len(data)
    return data[start:end], end + 1


def _fast_rows(lines: list[bytes], num_frames: int, C: int) -> np.ndarray | None:
    """``(T, C)`` values when every row parses and the shape and finiteness are right, else ``None``."""
    if num_frames == 0 or C == 0:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.loadtxt(lines, dtype=np.float64, comments=None, ndmin=2)
    except Exception:  # any rejection: the checked path says what and where
        return None
    if values.shape != (num_frames, C) or not np.isfinite(values).all():
        return None
    return values


def _checked_rows(lines: list[bytes], num_frames: int, C: int, ft_line: int, err) -> np.ndarray:
    """The MOTION rows parsed line by line (one split per line, one vectorised float conversion),
    raising the error for the first bad line."""
    first_row_line = ft_line + 1
    lines = list(lines)
    if lines and lines[-1] == b"":
        lines.pop()
    toks = [ln.split() for ln in lines]
    counts = np.fromiter(map(len, toks), dtype=np.int64, count=len(toks))
    row_idx = np.flatnonzero(counts)
    if row_idx.size < num_frames:
        last = first_row_line + (int(row_idx[-1]) if row_idx.size else -1)
        raise err(
            f"'Frames: {num_frames}' but the file has only {row_idx.size} frame rows (truncated?)",
            max(last, ft_line),
        )
    if row_idx.size > num_frames:
        raise err(
            f"more frame rows than 'Frames: {num_frames}' (row {num_frames + 1})",
            first_row_line + int(row_idx[num_frames]),
        )
    bad = np.flatnonzero(counts[row_idx] != C)
    if bad.size:
        k = int(row_idx[bad[0]])
        raise err(f"frame {bad[0]} has {counts[k]} values, expected {C} channels", first_row_line + k)
    flat = list(chain.from_iterable(toks))
    try:
        values = np.array(flat, dtype=np.float64).reshape(num_frames, C)
    except ValueError:
        for k in row_idx.tolist():
            for col, t in enumerate(toks[k]):
                try:
                    float(t)
                except ValueError:
                    raise err(
                        f"non-numeric value {t[:30].decode('utf-8', 'replace')!r} in column {col + 1}",
                        first_row_line + k,
                    ) from None
        raise err("the MOTION values could not be parsed as numbers", first_row_line) from None
    finite = np.isfinite(values)
    if not finite.all():
        f, col = np.argwhere(~finite)[0]
        raise err(f"value {toks[int(row_idx[f])][col].decode('utf-8', 'replace')!r} in column {col + 1} is not finite",
                  first_row_line + int(row_idx[f]))
    return values


def parse_bvh(data: bytes | str, unit: str | float = "cm", name: str = "", path: str | None = None) -> Motion:
    """Parse the text of a BVH file (see :func:`read_bvh`); ``path`` only names the source in errors."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    scale = unit_scale(unit)

    def err(msg: str, line: int | None = None) -> BVHError:
        return BVHError(msg, path, line)

    m = re.search(rb"(?m)^[ \t]*MOTION[ \t]*\r?$", data)
    head_bytes = data if m is None else data[: m.start()]
    try:
        header = head_bytes.decode("utf-8")
    except UnicodeDecodeError as exc:
        bad_line = data[: exc.start].count(b"\n") + 1
        raise err(f"the hierarchy is not UTF-8 text ({exc.reason})", bad_line) from None
    nodes, last_line = _parse_hierarchy(header, err)  # a truncated hierarchy fails here, naming its last line
    if m is None:
        raise err("no MOTION line after the hierarchy (truncated file?)", last_line)
    motion_line = header.count("\n") + 1
    skeleton = _build_skeleton(nodes, scale, err, motion_line)

    num_frames, frame_time, ft_line, pos = _motion_header(data, m.end(), motion_line, err)

    # MOTION rows: numpy's C parser on the whole block; only a file it rejects goes through the
    # line-by-line checks, which find the first bad line for the error message
    C = skeleton.num_channels
    lines = data[pos:].split(b"\n")
    values = _fast_rows(lines, num_frames, C)
    if values is None:
        values = _checked_rows(lines, num_frames, C, ft_line, err)
    rot, root, jt = _motion_from_channels(skeleton, values, scale)
    if not (np.isfinite(root).all() and (jt is None or np.isfinite(jt).all())):
        raise err("a position value overflows once converted to metres", ft_line + 1)
    try:
        return Motion(skeleton, rot, root, jt, 1.0 / frame_time, name, values, scale)
    except ValueError as exc:  # e.g. a frame time so small that the frame rate overflows
        raise err(f"invalid motion: {exc}", ft_line) from None


def _motion_header(data: bytes, pos: int, motion_line: int, err: Any) -> tuple[int, float, int, int]:
    """The MOTION header after the MOTION line (ending at ``pos``): "Frames: N" and "Frame Time: dt" on the
    next non-blank lines. Returns the frame count, the frame time (s), the frame time's line and where the
    rows start."""
    pos = data.find(b"\n", pos)
    pos = len(data) if pos < 0 else pos + 1
    line_no = motion_line
    fields: list[tuple[bytes, int]] = []
    while len(fields) < 2:
        if pos >= len(data):
            want = "Frames:" if not fields else "Frame Time:"
            raise err(f"file ends before the {want!r} line (truncated?)", line_no)
        raw, pos = _next_line(data, pos)
        line_no += 1
        if raw.strip():
            fields.append((raw.strip(), line_no))
    (fr, fr_line), (ft, ft_line) = fields
    mf = re.fullmatch(rb"Frames:\s*(\S+)", fr)
    if mf is None:
        raise err(f"expected 'Frames: <count>', got {fr[:60].decode('utf-8', 'replace')!r}", fr_line)
    try:
        num_frames = int(mf.group(1))
    except ValueError:
        raise err(f"frame count is not an integer: {mf.group(1)[:30].decode('utf-8', 'replace')!r}", fr_line) from None
    if num_frames < 0:
        raise err(f"negative frame count {num_frames}", fr_line)
    mt = re.fullmatch(rb"Frame\s+Time:\s*(\S+)", ft)
    if mt is None:
        raise err(f"expected 'Frame Time: <seconds>', got {ft[:60].decode('utf-8', 'replace')!r}", ft_line)
    try:
        frame_time = float(mt.group(1))
    except ValueError:
        raise err(f"frame time is not a number: {mt.group(1)[:30].decode('utf-8', 'replace')!r}", ft_line) from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise err(f"frame time must be positive, got {frame_time}", ft_line)
    return num_frames, frame_time, ft_line, pos


def read_bvh(path: str | PathLike[str], unit: str | float = "cm") -> Motion:
    """Read a BVH file.

    Parameters
    ----------
    path
        The file.
    unit
        The file's length unit (BVH does not say): ``"cm"`` (MANN), ``"m"``, ``"mm"``, ``"in"``, ``"ft"``
        or metres per unit. Every length is returned in metres.

    Returns
    -------
    Motion
        ``rotations (T, J, 3, 3)``, ``root_translation (T, 3)`` metres (the root's position channels; its
        OFFSET is not added), ``joint_translations`` when non-root joints have position channels,
        ``fps = 1 / Frame Time``, ``name`` the file's stem, and the raw ``channel_values (T, C)``
        (degrees and file units) with ``channel_scale`` metres per file unit.

    Raises
    ------
    BVHError
        For a bad file, naming the file and the line.
    """
    p = Path(path)
    data = p.read_bytes()
    return parse_bvh(data, unit=unit, name=p.stem, path=str(p))


# ---------------------------------------------------------------------------------------------- writing
def _fmt(x: float) -> str:
    return f"{x:.15g}"


def _frame_time_text(fps: float) -> str:
    """The shortest decimal frame time that reads back as ``fps`` (e.g. MANN's ``0.0166667``)."""
    dt = 1.0 / fps
    for digits in range(6, 18):
        txt = f"{dt:.{digits}g}"
        if 1.0 / float(txt) == fps:
            return txt
    return repr(dt)


def _rows(values: np.ndarray) -> Iterable[str]:
    fmt = " ".join(["%.15g"] * values.shape[1]) if values.shape[1] else ""
    for row in values:
        yield (fmt % tuple(row.tolist())) if fmt else ""


def _channel_matrix(motion: Motion, scale: float) -> np.ndarray:
    """``(T, C)`` channel values for writing: the raw values read where they still agree with the motion,
    else values converted from the rotations (Euler in each joint's order) and translations."""
    sk = motion.skeleton
    T, J = motion.num_frames, sk.num_joints
    cols = _channel_columns(sk)
    raw = motion.channel_values
    raw_rot_ok = raw_pos_ok = False
    if raw is not None and motion.channel_scale is not None and T:  # Motion checks: values come with a scale
        rot, root, jt = _motion_from_channels(sk, raw, motion.channel_scale)
        raw_rot_ok = bool(np.allclose(rot, motion.rotations, rtol=0, atol=1e-9))
        same_pos = np.allclose(root, motion.root_translation, rtol=0, atol=1e-12)
        if jt is not None:
            same_pos = same_pos and motion.joint_translations is not None and np.allclose(
                jt, motion.joint_translations, rtol=0, atol=1e-12
            )
        raw_pos_ok = bool(same_pos) and motion.channel_scale == scale
    out = np.zeros((T, len(cols)))
    if not raw_rot_ok:
        angles = np.zeros((T, J, 3))
        by_order: dict[str, list[int]] = {}
        for j in range(J):
            by_order.setdefault(sk.euler_order(j), []).append(j)
        with torch.no_grad():
            for order, js in by_order.items():
                angles[:, js] = np.rad2deg(matrix_to_euler(torch.from_numpy(motion.rotations[:, js].copy()), order).numpy())
        for j in range(J):
            n_rot = len(sk.rotation_axes(j))
            if n_rot < 3 and T:
                extra = np.abs(angles[:, j, n_rot:]).max()
                if extra > 1e-6:
                    raise ValueError(
                        f"joint {sk.names[j]!r} has rotation channels {sk.rotation_axes(j) or 'none'} but its "
                        f"rotation needs the other axes too ({extra:.3g} degrees): it cannot be written"
                    )
    trans = np.broadcast_to(sk.offsets, (T, J, 3)).copy()
    trans[:, 0] = motion.root_translation
    if motion.joint_translations is not None:
        mask = sk.translating.copy()
        mask[0] = False
        trans[:, mask] = motion.joint_translations[:, mask]
    for j in range(J):
        pos_axes = [c[0] for c in sk.channels[j] if c.endswith("position")]
        for k, a in enumerate("XYZ"):
            if a not in pos_axes and T:
                dev = np.abs(trans[:, j, k] - sk.offsets[j, k]).max()
                if dev > 1e-9:
                    raise ValueError(
                        f"joint {sk.names[j]!r} moves along {a} ({dev:.3g} m from its offset) but has no "
                        f"{a}position channel: it cannot be written"
                    )
    for j, c, col in cols:
        if c.endswith("rotation"):
            out[:, col] = raw[:, col] if raw is not None and raw_rot_ok else angles[:, j, sk.euler_order(j).index(c[0])]
        else:
            with np.errstate(over="ignore"):  # an overflow is refused by the caller, naming the frame
                out[:, col] = raw[:, col] if raw is not None and raw_pos_ok else trans[:, j, "XYZ".index(c[0])] / scale
    return out


def _check_writable(motion: Motion, scale: float) -> None:
    """Refuse, before writing, anything :func:`parse_bvh` would refuse in the text (names, numbers)."""
    sk = motion.skeleton
    for j, name in enumerate(sk.names):
        if not isinstance(name, str) or not name or any(c.isspace() for c in name) or name in _KEYWORDS:
            raise ValueError(f"joint {j} is named {name!r}: a BVH joint name must be one word (no spaces) and "
                             f"not a keyword {sorted(_KEYWORDS)}")
    fps = float(motion.fps)
    dt = float(_frame_time_text(fps)) if math.isfinite(fps) and fps > 0 else math.nan
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(1.0 / dt)):
        raise ValueError(f"frame rate {motion.fps!r} gives a frame time that a BVH file cannot hold")
    for what, arr, names in (("OFFSET of joint", sk.offsets, sk.names),
                             ("End Site OFFSET under joint", sk.end_site_offsets,
                              [sk.names[p] for p in sk.end_site_parents.tolist()])):
        with np.errstate(over="ignore"):
            bad = ~np.isfinite(np.asarray(arr) / scale).all(axis=-1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{what} {names[k]!r} is not finite in the file's unit: it cannot be written")


def format_bvh(motion: Motion, unit: str | float = "cm") -> str:
    """The text of a BVH file for ``motion`` (see :func:`write_bvh`); iterative, so any depth works."""
    scale = unit_scale(unit)
    _check_writable(motion, scale)
    sk = motion.skeleton
    kids: list[list[int]] = [[] for _ in range(sk.num_joints)]
    for j in range(1, sk.num_joints):
        kids[int(sk.parents[j])].append(j)
    sites: list[list[int]] = [[] for _ in range(sk.num_joints)]
    for e, p in enumerate(sk.end_site_parents.tolist()):
        sites[p].append(e)
    out = ["HIERARCHY"]

    def vec(v: np.ndarray) -> str:
        return " ".join(_fmt(x) for x in (v / scale).tolist())

    # depth first with an explicit stack: ("open", joint, depth) writes the joint's head and schedules its
    # children, then ("close", joint, depth) writes its end sites and closing brace
    order: list[int] = []  # file order of the joints (depth first)
    stack: list[tuple[str, int, int]] = [("open", 0, 0)]
    while stack:
        kind, j, depth = stack.pop()
        ind = "  " * depth
        if kind == "open":
            order.append(j)
            out.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {sk.names[j]}")
            out.append(ind + "{")
            out.append(f"{ind}  OFFSET {vec(sk.offsets[j])}")
            out.append(f"{ind}  CHANNELS {len(sk.channels[j])}" + "".join(" " + c for c in sk.channels[j]))
            stack.append(("close", j, depth))
            stack.extend(("open", k, depth + 1) for k in reversed(kids[j]))
        else:
            for e in sites[j]:
                out.append(f"{ind}  End Site")
                out.append(ind + "  {")
                out.append(f"{ind}    OFFSET {vec(sk.end_site_offsets[e])}")
                out.append(ind + "  }")
            out.append(ind + "}")
    values = _channel_matrix(motion, scale)
    bad = ~np.isfinite(values)
    if bad.any():
        f, c = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(f"frame {f}, channel {c}: value {values[f, c]} is not finite in the file's unit: "
                         "it cannot be written")
    # file order is depth first; the skeleton's order may differ (parents before children only)
    starts = np.cumsum([0] + [len(c) for c in sk.channels])
    perm = np.concatenate([np.arange(starts[j], starts[j + 1]) for j in order]).astype(np.int64)
    values = values[:, perm]
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {_frame_time_text(motion.fps)}")
    out.extend(_rows(values))
    return "\n".join(out) + "\n"


def write_bvh(path: str | PathLike[str], motion: Motion, unit: str | float = "cm") -> None:
    """Write ``motion`` as a BVH file, atomically (a temporary file renamed into place).

    Parameters
    ----------
    path
        Destination.
    motion
        The motion. Its raw ``channel_values`` are written when they still agree with its rotations and
        translations (so writing what was read reproduces the file's numbers); otherwise rotations are
        converted to Euler angles in each joint's channel order (degrees) and translations to ``unit``.
    unit
        The length unit of the file written (see :func:`read_bvh`).

    Raises
    ------
    ValueError
        When a joint's rotation or translation cannot be expressed with its channels.

    Notes
    -----
    Joints are written depth first from the root; a skeleton whose order is not depth first is read
    back in depth-first order. End sites are written after their parent's child joints.
    """
    text = format_bvh(motion, unit)
    with atomic_write(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(text)
