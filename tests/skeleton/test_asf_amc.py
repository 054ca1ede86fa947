"""ASF/AMC reading on CMU subject 35: the raw channels reproduce cmu35WalkJog.mat; the motion is sane."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from skeleton import AcclaimError, read_amc_channels, read_asf_amc, read_bvh, write_bvh
from skeleton.asf_amc import read_asf
from tests.conftest import require_data


@pytest.fixture(scope="module")
def cmu():
    d = require_data("cmu")
    return d / "35.asf", d / "35_01.amc"


def test_raw_channels_reproduce_cmu35walkjog_mat(cmu):
    values, labels = read_amc_channels(*cmu)
    assert values.shape == (358, 62) and len(labels) == 62
    assert labels[:6] == ("root.TX", "root.TY", "root.TZ", "root.RX", "root.RY", "root.RZ")
    assert labels[6:9] == ("lfemur.rx", "lfemur.ry", "lfemur.rz")  # ASF bone order: lhipjoint has no dof
    Y = scipy.io.loadmat(require_data("cmu", "cmu35WalkJog.mat"))["Y"]
    assert Y.shape == (2644, 62)
    # the .mat holds the same decimal numbers parsed to float64: equal exactly
    np.testing.assert_array_equal(Y[:90], values[::4])
    assert not np.array_equal(Y[90:180], values[::4][:90])  # and the next trial is different


def test_motion_in_metres_with_preserved_bones(cmu):
    m = read_asf_amc(*cmu)
    asf = read_asf(cmu[0])
    sk = m.skeleton
    assert m.num_frames == 358 and m.fps == 120.0 and sk.num_joints == 31 and sk.num_end_sites == 7
    assert sk.names[0] == "root" and set(sk.names[1:]) == set(asf.bones)
    scale = 0.0254 / 0.45  # metres per file unit: inches * 0.45 (see asf_amc's notes)
    # each bone's vector, in metres, is the offset of its children (or its end site)
    lf, lt = sk.index("lfemur"), sk.index("ltibia")
    b = asf.bones.index("lfemur")
    np.testing.assert_allclose(sk.offsets[lt], asf.length[b] * asf.direction[b] * scale, atol=1e-15)
    assert sk.parents[lt] == lf
    pos = m.positions(include_end_sites=True)
    J = sk.num_joints
    d = np.linalg.norm(pos[:, 1:J] - pos[:, sk.parents[1:]], axis=-1)
    np.testing.assert_allclose(d, np.broadcast_to(sk.bone_lengths()[1:], d.shape), atol=1e-12)
    # a walking adult: hips about 1 m up, head end 1.5-1.8 m, toes near the ground, forward travel
    assert 0.85 < m.root_translation[:, 1].mean() < 1.1
    head = pos[:, J + list(sk.end_site_parents).index(sk.index("head"))]
    assert 1.5 < head[:, 1].mean() < 1.8
    toes = pos[:, [J + k for k, p in enumerate(sk.end_site_parents) if sk.names[p] in ("ltoes", "rtoes")]]
    assert -0.05 < toes[..., 1].min(axis=1).max() < 0.15  # one foot on the ground in every frame
    assert np.linalg.norm(m.root_translation[-1, [0, 2]] - m.root_translation[0, [0, 2]]) > 1.5
    # the left and right legs have (nearly) the same length
    legs = [sum(sk.bone_lengths()[sk.index(f"{s}{n}")] for n in ("tibia", "foot", "toes")) for s in "lr"]
    assert abs(legs[0] - legs[1]) < 0.03


def test_cmu_motion_writes_as_bvh(cmu, tmp_path):
    m = read_asf_amc(*cmu).slice(0, 60)
    write_bvh(tmp_path / "35_01.bvh", m, unit="cm")
    back = read_bvh(tmp_path / "35_01.bvh", unit="cm")
    np.testing.assert_allclose(back.positions(True), m.positions(True), atol=1e-10)


def test_bad_acclaim_files_name_the_line(cmu, tmp_path):
    asf_text = cmu[0].read_text().replace("\r\n", "\n")
    amc_lines = cmu[1].read_text().replace("\r\n", "\n").split("\n")
    good_asf = tmp_path / "ok.asf"
    good_asf.write_text(asf_text)
    k = [i for i, ln in enumerate(amc_lines) if ln.startswith("lfemur")][2]
    bad = amc_lines.copy()
    bad[k] = "lfemur 1.0 2.0"
    (tmp_path / "a.amc").write_text("\n".join(bad))
    with pytest.raises(AcclaimError, match="bone 'lfemur': expected 3 numbers, got 2") as e:
        read_amc_channels(good_asf, tmp_path / "a.amc")
    assert e.value.line == k + 1
    bad[k] = "lfemurx 1.0 2.0 3.0"
    (tmp_path / "b.amc").write_text("\n".join(bad))
    with pytest.raises(AcclaimError, match="unknown bone 'lfemurx'") as e:
        read_asf_amc(good_asf, tmp_path / "b.amc")
    assert e.value.line == k + 1
    bad[k] = "lfemur 1.0 x 3.0"
    (tmp_path / "c.amc").write_text("\n".join(bad))
    with pytest.raises(AcclaimError, match="expected numbers") as e:
        read_asf_amc(good_asf, tmp_path / "c.amc")
    assert e.value.line == k + 1
    lines = asf_text.split("\n")
    cut = [i for i, ln in enumerate(lines) if "name ltibia" in ln][0]
    (tmp_path / "cut.asf").write_text("\n".join(lines[: cut + 2]))
    with pytest.raises(AcclaimError, match="not closed"):
        read_asf(tmp_path / "cut.asf")
    j = [i for i, ln in enumerate(lines) if "name rfemur" in ln][0]
    dup = lines.copy()
    dup[j] = dup[j].replace("rfemur", "lfemur")
    (tmp_path / "dup.asf").write_text("\n".join(dup))
    with pytest.raises(AcclaimError, match="duplicate bone name 'lfemur'") as e:
        read_asf(tmp_path / "dup.asf")
    assert e.value.line == j + 1


def _first_frames(path, n: int) -> str:
    lines = path.read_text().replace("\r\n", "\n").split("\n")
    starts = [i for i, ln in enumerate(lines) if ln.strip().isdigit()]
    return "\n".join(lines[: starts[n]]) + "\n"


@pytest.mark.parametrize(
    "target, old, new, match",
    [
        ("asf", "length 0.45", "length 1e-320", "units length"),
        ("asf", "length 7.41015", "length -3", "bone length must be >= 0"),
        ("asf", ":hierarchy", ":hierarchyx", "missing :bonedata or :hierarchy"),
        ("asf", "    root lhipjoint", "    root lhipjointx", "unknown bone 'lhipjointx'"),
        ("asf", "    lhipjoint lfemur", "    lhipjoint lfemur rfemur", "two parents"),
        ("asf", "dof rx ry rz", "dof rx ry rz tx", "bone 'lfemur': expected 4 numbers"),
        ("amc", "\n2\n", "\n-2\n", "unknown bone '-2'"),
        ("amc", "\n2\n", "\n\u0663\n", "unknown bone"),  # a non-ASCII digit is not a frame number
        ("amc", "\n2\n", "\n7\n", "frame 7 follows frame 1"),
    ],
)
def test_every_acclaim_error_names_the_file_and_line(cmu, tmp_path, target, old, new, match):
    asf_text = cmu[0].read_text().replace("\r\n", "\n")
    amc_text = _first_frames(cmu[1], 6)
    if target == "asf":
        assert old in asf_text
        asf_text = asf_text.replace(old, new, 1)
    else:
        assert old in amc_text
        amc_text = amc_text.replace(old, new, 1)
    (tmp_path / "s.asf").write_text(asf_text)
    (tmp_path / "m.amc").write_text(amc_text)
    with pytest.raises(AcclaimError, match=match) as e:
        read_asf_amc(tmp_path / "s.asf", tmp_path / "m.amc")
    assert e.value.line is not None and e.value.path is not None, str(e.value)
    text = asf_text if e.value.path.endswith(".asf") else amc_text
    assert 1 <= e.value.line <= text.count("\n") + 1


def test_translation_dofs_and_huge_roots_name_their_line(cmu, tmp_path):
    asf_text = cmu[0].read_text().replace("\r\n", "\n")
    lines = asf_text.split("\n")
    k = [i for i, ln in enumerate(lines) if ln.strip().startswith("dof rx ry rz")][0]
    lines[k] = lines[k].replace("dof rx ry rz", "dof rx ry tx")
    (tmp_path / "t.asf").write_text("\n".join(lines))
    amc = _first_frames(cmu[1], 3)
    (tmp_path / "m.amc").write_text(amc)
    with pytest.raises(AcclaimError, match="translation/length dofs") as e:
        read_asf_amc(tmp_path / "t.asf", tmp_path / "m.amc")
    assert e.value.line == k + 1
    (tmp_path / "s.asf").write_text(asf_text)
    amc_lines = amc.split("\n")
    r = [i for i, ln in enumerate(amc_lines) if ln.startswith("root")][1]
    toks = amc_lines[r].split()
    toks[1] = "1e307"
    amc_lines[r] = " ".join(toks)
    (tmp_path / "h.amc").write_text("\n".join(amc_lines))
    with pytest.raises(AcclaimError, match="overflows") as e:
        read_asf_amc(tmp_path / "s.asf", tmp_path / "h.amc", length_scale=1e10)
    assert e.value.line == [i for i, ln in enumerate(amc_lines[:r]) if ln.strip().isdigit()][-1] + 1
