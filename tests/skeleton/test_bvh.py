"""BVH reading and writing on the real MANN clips: frame counts, exact round trips, conversions,
bad files naming the line, and a fuzz test on mutated real files."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skeleton import BVHError, Motion, Skeleton, read_bvh, write_bvh
from skeleton.bvh import format_bvh, parse_bvh
from skeleton.rotations import euler_to_matrix
from tests.conftest import require_data

SMALL_CLIP = "D1_047_KAN01_001"  # any MANN clip works; the tests only need its hierarchy and some rows


def _mann_files() -> list[Path]:
    root = require_data("mann-dog")
    return sorted(root.glob("train/*.bvh")) + sorted(root.glob("test/*.bvh"))


@pytest.fixture(scope="module")
def mann_clips() -> dict[str, tuple[Path, Motion]]:
    """Every MANN clip, parsed once."""
    return {p.stem: (p, read_bvh(p, unit="cm")) for p in _mann_files()}


@pytest.fixture(scope="module")
def small_text() -> str:
    """A real clip's text (its hierarchy and first 40 rows, ``Frames:`` set to 40), LF line ends."""
    path = require_data("mann-dog", "test", f"{SMALL_CLIP}.bvh")
    lines = path.read_text().replace("\r\n", "\n").split("\n")
    k = lines.index("Frames:" + lines[[ln.startswith("Frames:") for ln in lines].index(True)][7:])
    out = lines[: k] + ["Frames: 40", lines[k + 1]] + lines[k + 2 : k + 42]
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------ real files
def test_every_mann_clip_parses_with_its_frame_count(mann_clips):
    assert len(mann_clips) == 42
    total = 0
    for stem, (path, m) in mann_clips.items():
        declared = int(re.search(rb"Frames:\s*(\d+)", path.read_bytes()).group(1))
        assert m.num_frames == declared, stem
        assert m.name == stem and abs(m.fps - 1 / 0.0166667) < 1e-9
        sk = m.skeleton
        assert sk.num_joints == 21 and sk.num_end_sites == 6 and sk.num_channels == 66
        assert m.channel_values.shape == (declared, 66)
        assert np.isfinite(m.rotations).all()
        total += declared
    assert total > 70_000
    # all clips share one skeleton apart from the root OFFSET (which the MANN convention does not use)
    first = next(iter(mann_clips.values()))[1].skeleton
    for _, m in mann_clips.values():
        assert np.array_equal(m.skeleton.offsets[1:], first.offsets[1:]) and m.skeleton.same_topology(first)


def test_units_and_mann_root_convention(mann_clips):
    path, m = mann_clips[SMALL_CLIP]
    assert m.skeleton.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert all(m.skeleton.euler_order(j) == "ZXY" for j in range(21))
    # the root position is the channels in metres (OFFSET not added)
    np.testing.assert_allclose(m.root_translation, m.channel_values[:, :3] * 0.01, rtol=0, atol=1e-15)
    mm = read_bvh(path, unit="mm")
    np.testing.assert_allclose(mm.root_translation * 10, m.root_translation, atol=1e-12)
    np.testing.assert_allclose(mm.skeleton.offsets * 10, m.skeleton.offsets, atol=1e-12)
    np.testing.assert_array_equal(mm.rotations, m.rotations)
    assert read_bvh(path, unit=0.01).skeleton == m.skeleton
    with pytest.raises(ValueError, match="unknown unit"):
        read_bvh(path, unit="furlong")


def test_write_read_round_trip_is_exact(mann_clips, tmp_path):
    path, m = mann_clips[SMALL_CLIP]
    out = tmp_path / "copy.bvh"
    write_bvh(out, m, unit="cm")
    back = read_bvh(out, unit="cm")
    assert back.skeleton == m.skeleton
    np.testing.assert_array_equal(back.channel_values, m.channel_values)
    np.testing.assert_array_equal(back.rotations, m.rotations)
    np.testing.assert_array_equal(back.root_translation, m.root_translation)
    assert back.num_frames == m.num_frames and abs(back.fps - m.fps) < 1e-9
    # to the printed precision: every number of the file is written back as the same number
    orig = path.read_text().split()
    new = out.read_text().split()
    assert len(orig) == len(new)
    for a, b in zip(orig, new, strict=True):
        if a != b:
            assert float(a) == float(b), (a, b)
    assert not list(tmp_path.glob("*.tmp"))


def test_write_from_rotation_matrices_converts_to_each_joints_order(mann_clips, tmp_path):
    _, m = mann_clips[SMALL_CLIP]
    m = m.slice(0, 200)
    plain = dataclasses.replace(m, channel_values=None, channel_scale=None)
    write_bvh(tmp_path / "plain.bvh", plain, unit="m")
    back = read_bvh(tmp_path / "plain.bvh", unit="m")
    np.testing.assert_allclose(back.rotations, m.rotations, atol=1e-12)
    np.testing.assert_allclose(back.root_translation, m.root_translation, atol=1e-14)
    np.testing.assert_allclose(back.positions(True), m.positions(True), atol=1e-12)
    # raw values that no longer match the rotations are not written
    other = m.rotations[::-1].copy()
    stale = dataclasses.replace(m, rotations=other)
    write_bvh(tmp_path / "stale.bvh", stale, unit="cm")
    np.testing.assert_allclose(read_bvh(tmp_path / "stale.bvh").rotations, other, atol=1e-12)


def _layout_skeleton() -> Skeleton:
    channels = (
        ("Yrotation", "Xposition", "Zrotation", "Yposition", "Xrotation", "Zposition"),  # mixed root
        ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"),  # translating joint
        ("Yrotation", "Zrotation", "Xrotation"),
        ("Xrotation",),  # one axis only
        (),  # no channels
        ("Zrotation", "Yrotation", "Xrotation"),
        ("Zposition", "Xrotation", "Zrotation"),  # partial translation + partial rotation
    )
    rng = np.random.default_rng(0)
    return Skeleton(
        tuple(f"joint{i}" for i in range(7)), [-1, 0, 1, 1, 3, 0, 5], rng.normal(size=(7, 3)).round(4),
        channels, end_site_parents=[2, 4, 4, 6], end_site_offsets=rng.normal(size=(4, 3)).round(3),
    )


def test_any_channel_layout_round_trips(tmp_path):
    sk = _layout_skeleton()
    rng = np.random.default_rng(1)
    T, J = 25, sk.num_joints
    rot = np.empty((T, J, 3, 3))
    for j in range(J):
        a = rng.uniform(-np.pi, np.pi, size=(T, 3))
        a[:, 1] = rng.uniform(-1.5, 1.5, size=T)
        a[:, len(sk.rotation_axes(j)):] = 0.0  # axes without a channel do not turn
        rot[:, j] = euler_to_matrix(torch.from_numpy(a), sk.euler_order(j)).numpy()
    jt = np.broadcast_to(sk.offsets, (T, J, 3)).copy()
    jt[:, 1] += rng.normal(size=(T, 3)) * 0.1
    jt[:, 6, 2] += rng.normal(size=T) * 0.1
    m = Motion(sk, rot, rng.normal(size=(T, 3)), jt, fps=30.0, name="layout")
    write_bvh(tmp_path / "layout.bvh", m, unit="mm")
    back = read_bvh(tmp_path / "layout.bvh", unit="mm")
    assert back.skeleton.same_topology(sk) and back.skeleton.allclose(sk, atol=1e-15)
    assert back.skeleton.end_site_parents.tolist() == [2, 4, 4, 6]
    np.testing.assert_allclose(back.rotations, rot, atol=1e-12)
    np.testing.assert_allclose(back.root_translation, m.root_translation, atol=1e-15)
    np.testing.assert_allclose(back.joint_translations[:, [1, 6]], jt[:, [1, 6]], atol=1e-15)
    np.testing.assert_allclose(back.positions(True), m.positions(True), atol=1e-12)
    assert back.fps == pytest.approx(30.0, rel=1e-14)
    # a rotation the channels cannot express is refused, and no file is left behind
    bad = rot.copy()
    bad[:, 3] = euler_to_matrix(torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64), "XYZ").numpy()
    with pytest.raises(ValueError, match="joint3"):
        write_bvh(tmp_path / "bad.bvh", dataclasses.replace(m, rotations=bad))
    assert not (tmp_path / "bad.bvh").exists() and not list(tmp_path.glob("*.tmp"))


# ------------------------------------------------------------------------------------------ bad files
def _line_of(lines: list[str], predicate) -> int:
    return [i for i, ln in enumerate(lines) if predicate(ln)][0]


def _expect_error(text: str, line: int, match: str) -> BVHError:
    with pytest.raises(BVHError, match=match) as info:
        parse_bvh(text, path="bad.bvh")
    assert info.value.line == line, str(info.value)
    assert f"bad.bvh, line {line}:" in str(info.value)
    return info.value


def test_truncated_hierarchy(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: "JOINT LeftLeg" in s)
    _expect_error("\n".join(lines[: k + 3]) + "\n", k + 3, "truncated")


def test_missing_motion_line(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: s.strip() == "MOTION")
    _expect_error("\n".join(lines[:k]) + "\n", k, "no MOTION line")


def test_wrong_number_of_values_in_a_row(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: s.startswith("Frame Time")) + 5
    lines[k] = " ".join(lines[k].split()[:-1])
    _expect_error("\n".join(lines), k + 1, "frame 4 has 65 values, expected 66")
    lines[k] = lines[k] + " 1.0 2.0"
    _expect_error("\n".join(lines), k + 1, "67 values")


def test_fewer_rows_than_frames(small_text):
    lines = small_text.rstrip("\n").split("\n")
    text = "\n".join(lines[:-3]) + "\n"
    _expect_error(text, len(lines) - 3, "'Frames: 40' but the file has only 37 frame rows")


def test_more_rows_than_frames(small_text):
    text = small_text.replace("Frames: 40", "Frames: 38")
    lines = text.split("\n")
    _expect_error(text, _line_of(lines, lambda s: s.startswith("Frame Time")) + 40, "more frame rows")


def test_non_numeric_value(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: s.startswith("Frame Time")) + 10
    toks = lines[k].split()
    toks[17] = "12.5abc"
    lines[k] = " ".join(toks)
    _expect_error("\n".join(lines), k + 1, "non-numeric value '12.5abc' in column 18")
    toks[17] = "nan"
    lines[k] = " ".join(toks)
    _expect_error("\n".join(lines), k + 1, "not finite")


def test_unknown_channel_name(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: "JOINT Neck" in s) + 3
    assert "CHANNELS" in lines[k]
    lines[k] = lines[k].replace("Xrotation", "Wrotation")
    _expect_error("\n".join(lines), k + 1, "unknown channel name 'Wrotation' in 'Neck'")


def test_duplicate_joint_names(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: "JOINT Tail1" in s)
    lines[k] = lines[k].replace("Tail1", "Spine")
    e = _expect_error("\n".join(lines), k + 1, "duplicate joint name 'Spine'")
    assert "first defined on line" in str(e)


def test_bad_header_fields(small_text):
    lines = small_text.split("\n")
    k = _line_of(lines, lambda s: s.startswith("Frames:"))
    _expect_error(small_text.replace("Frames: 40", "Frames: many"), k + 1, "frame count")
    _expect_error(small_text.replace("Frame Time:", "Frame Tim:"), k + 2, "Frame Time")
    lines2 = small_text.split("\n")
    j = _line_of(lines2, lambda s: "OFFSET 8 0 0" in s)
    lines2[j] = lines2[j].replace("8", "eight", 1)
    _expect_error("\n".join(lines2), j + 1, "expected a number, got 'eight'")


def test_reader_error_is_a_value_error_and_nothing_is_returned(tmp_path, small_text):
    p = tmp_path / "cut.bvh"
    p.write_text(small_text[: len(small_text) // 2])
    with pytest.raises(ValueError) as info:
        read_bvh(p)
    assert isinstance(info.value, BVHError) and info.value.path == str(p)


# ------------------------------------------------------------------------------------------------ fuzz
_REPLACEMENTS = ["abc", "1e999", "nan", "-", "{", "}", "JOINT", "End", "Site", "ROOT", "OFFSET", "CHANNELS",
                 "MOTION", "Frames:", "7", "-3.5", "0", "1e-320", "Xposition", "Qrotation", "\xe9", "1_0", "0x10"]


@st.composite
def _mutations(draw):
    return draw(st.lists(
        st.tuples(st.sampled_from(["delete", "duplicate", "replace", "truncate", "swap", "insert", "bytes"]),
                  st.integers(0, 10**6), st.integers(0, 10**6), st.sampled_from(_REPLACEMENTS)),
        min_size=1, max_size=3,
    ))


def _mutate(text: str, ops) -> bytes:
    lines = text.split("\n")
    data = None
    for kind, a, b, rep in ops:
        if data is not None:
            break
        n = len(lines)
        i, j = a % n, b % n
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        elif kind == "swap":
            lines[i], lines[j] = lines[j], lines[i]
        elif kind == "insert":
            lines.insert(i, rep)
        elif kind == "replace":
            toks = lines[i].split()
            if toks:
                toks[b % len(toks)] = rep
                lines[i] = " ".join(toks)
        elif kind == "truncate":
            joined = "\n".join(lines).encode()
            data = joined[: (a * 7919 + b) % len(joined)]
        elif kind == "bytes":
            joined = bytearray("\n".join(lines).encode())
            joined[(a * 7919 + b) % len(joined)] = b % 256
            data = bytes(joined)
    return data if data is not None else "\n".join(lines).encode()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=_mutations())
def test_fuzz_mutated_real_file_fails_only_with_bvh_error(small_text, ops):
    data = _mutate(small_text, ops)
    n_lines = data.count(b"\n") + 1
    try:
        m = parse_bvh(data, path="fuzz.bvh")
    except BVHError as exc:
        assert exc.line is None or 1 <= exc.line <= n_lines, str(exc)
        assert str(exc).startswith("fuzz.bvh")
        return
    # accepted: a consistent motion
    assert m.rotations.shape == (m.num_frames, m.skeleton.num_joints, 3, 3)
    assert np.isfinite(m.rotations).all() and np.isfinite(m.root_translation).all()
    assert format_bvh(m)  # and it can be written back


# ------------------------------------------------------------------------------------------ writer limits
def _chain(J: int, fps: float = 30.0, offset: float = 0.01) -> Motion:
    sk = Skeleton(tuple(f"j{i}" for i in range(J)), np.arange(-1, J - 1), np.tile([0.0, offset, 0.0], (J, 1)),
                  (("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"),)
                  + (("Zrotation",),) * (J - 1), np.array([J - 1]), np.zeros((1, 3)))
    return Motion(sk, np.broadcast_to(np.eye(3), (2, J, 3, 3)).copy(), np.zeros((2, 3)), None, fps)


def test_writer_handles_any_depth_the_reader_takes(tmp_path):
    m = _chain(1100)
    write_bvh(tmp_path / "deep.bvh", m)
    back = read_bvh(tmp_path / "deep.bvh")
    assert back.skeleton.names == m.skeleton.names
    np.testing.assert_allclose(back.skeleton.offsets, m.skeleton.offsets, atol=1e-15)


def test_writer_never_writes_what_the_reader_refuses(tmp_path):
    m = _chain(3)
    with pytest.raises(ValueError, match="OFFSET of joint 'j0' is not finite"):
        write_bvh(tmp_path / "a.bvh", _chain(3, offset=1e307), unit="in")  # 1e307 m is inf inches
    with pytest.raises(ValueError, match="frame time"):  # 1 / fps overflows: 'Frame Time: inf'
        write_bvh(tmp_path / "b.bvh", dataclasses.replace(m, fps=1e-320))
    with pytest.raises(ValueError, match="not finite"):
        write_bvh(tmp_path / "c.bvh", dataclasses.replace(m, root_translation=np.full((2, 3), 1e307)), unit="mm")
    sk = m.skeleton
    spaced = dataclasses.replace(m, skeleton=dataclasses.replace(sk, names=("j0", "OFFSET", "j2")))
    with pytest.raises(ValueError, match="one word"):
        write_bvh(tmp_path / "d.bvh", spaced)
    assert not list(tmp_path.iterdir())
