"""Every writer goes through one atomic writer that gives files the mode a plain ``open`` gives
(``0o666 & ~umask``, or the existing file's mode) and leaves no temporary file on failure."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from hgplvm.atomic import atomic_write


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    try:
        yield 0o640
    finally:
        os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_the_writers_honour_the_umask(tmp_path, umask_027):
    from estimators._files import savez_atomic
    from estimators.baselines import PCAPrior
    from estimators.dog import DogModel
    from estimators.evaluate import write_json
    from hgplvm import HGPLVM
    from skeleton import Motion, dogs, write_bvh
    from skeleton._atomic import atomic_write as skeleton_atomic_write
    from skeleton.features import FeatureLayout
    from tests.hgplvm.helpers import toy_data, toy_tree

    with atomic_write(tmp_path / "a.txt") as tmp:
        tmp.write_text("a")
    with skeleton_atomic_write(tmp_path / "b.txt") as tmp:
        tmp.write_text("b")
    savez_atomic(tmp_path / "c.npz", x=np.zeros(3))
    write_json({"x": 1}, tmp_path / "d.json")
    sk = dogs.mann_skeleton()
    J = sk.num_joints
    write_bvh(tmp_path / "e.bvh", Motion(sk, np.broadcast_to(np.eye(3), (2, J, 3, 3)).copy(), np.zeros((2, 3)),
                                          None, fps=30.0, name="still"))
    HGPLVM(toy_tree(), toy_data(30)).save(tmp_path / "f.safetensors")
    layout = FeatureLayout.for_skeleton(sk, dogs.MANN_PARTS)
    Y = np.random.default_rng(0).standard_normal((12, layout.num_columns))
    DogModel(PCAPrior(Y, 3, layout.part_columns), layout).save(tmp_path / "g.safetensors")  # written once
    assert DogModel.load(tmp_path / "g.safetensors").kind == "pca"
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == ["a.txt", "b.txt", "c.npz", "d.json", "e.bvh", "f.safetensors", "g.safetensors"]
    assert {n: _mode(tmp_path / n) for n in written} == {n: umask_027 for n in written}
    # an existing file keeps its own mode, as with open(path, "w")
    os.chmod(tmp_path / "a.txt", 0o600)
    with atomic_write(tmp_path / "a.txt") as tmp:
        tmp.write_text("again")
    assert _mode(tmp_path / "a.txt") == 0o600 and (tmp_path / "a.txt").read_text() == "again"


def test_a_failed_write_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_text("old")
    for error in (ValueError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(error)), atomic_write(target) as tmp:
            tmp.write_text("half")
            raise error
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]
    with pytest.raises(RuntimeError), atomic_write(tmp_path / "sub" / "new.bin") as tmp:
        raise RuntimeError
    assert not (tmp_path / "sub" / "new.bin").exists() and list((tmp_path / "sub").iterdir()) == []


def test_the_skeleton_copy_of_the_writer_is_the_same_code() -> None:
    """``skeleton/_atomic.py`` is a deliberate copy of ``hgplvm/atomic.py`` (the two packages never import
    each other): everything after the module docstrings must stay identical, so a fix lands in both."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    def code(rel: str) -> list[str]:
        text = (root / rel).read_text()
        first = ast.parse(text).body[0]
        assert isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant), f"{rel}: no module docstring"
        return text.splitlines()[first.end_lineno:]

    assert code("hgplvm/atomic.py") == code("skeleton/_atomic.py"), (
        "hgplvm/atomic.py and skeleton/_atomic.py differ below their docstrings: apply the change to both")
