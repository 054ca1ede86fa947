"""Every example runs end to end with CI-sized data and iterations and writes the figures it promises.

Each script runs in a subprocess from the repository root with ``CI=1`` (cut data and iterations) and
``--out`` a temporary folder. The figures a script must write are the ``name.png`` / ``name.gif`` its
docstring names (so the documentation and the outputs cannot drift apart). ``train_dog.py`` runs first
and saves its model; the dog examples after it are given that model (they check that it was trained on
their frames) instead of training their own.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import ROOT, require_data

EXAMPLES = ROOT / "examples"
#: run order: train_dog first (it saves the model the other dog examples reuse)
ORDER = ["train_dog", "latent_space", "fit_noisy_joints", "uncertainty", "walk_run_cmu", "fit_video"]
NEEDS = {"walk_run_cmu": ("cmu",), "fit_noisy_joints": ("mann-dog",), "uncertainty": ("mann-dog",)}


def _promised(script: Path) -> set[str]:
    doc = ast.get_docstring(ast.parse(script.read_text())) or ""
    return set(re.findall(r"``([A-Za-z0-9_]+\.(?:png|gif))``", doc))


def test_every_example_is_listed():
    found = {p.stem for p in EXAMPLES.glob("*.py") if not p.name.startswith("_")}
    assert found == set(ORDER)


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("examples")


@pytest.mark.slow
@pytest.mark.parametrize("name", ORDER)
def test_example_runs_and_writes_its_figures(name, out_dir):
    for part in NEEDS.get(name, ()):
        require_data(part)
    script = EXAMPLES / f"{name}.py"
    promised = _promised(script)
    assert promised, f"{script.name} names no figure in its docstring"
    out = out_dir / name
    env = {**os.environ, "CI": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    cmd = [sys.executable, str(script), "--out", str(out)]
    if name != "walk_run_cmu":
        cmd += ["--model", str(out_dir / "dog_model.safetensors")]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{script.name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    written = {p.name for p in out.iterdir()}
    assert promised <= written, f"{script.name}: missing {sorted(promised - written)}"
    assert not [p for p in written if ".tmp" in p], "a temporary file was left behind"
    for fname in sorted(promised):
        path = out / fname
        assert path.stat().st_size > 2000, f"{fname} is (nearly) empty"
        with Image.open(path) as im:
            w, h = im.size
            assert w >= 200 and h >= 150, f"{fname} is only {w}x{h} pixels"
            px = np.asarray(im.convert("L"), dtype=float)
            assert px.std() > 5, f"{fname} is blank"
            if fname.endswith(".gif"):
                assert getattr(im, "n_frames", 1) > 1, f"{fname} is not animated"
