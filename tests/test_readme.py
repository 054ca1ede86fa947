"""The README's "Using the library" snippet runs as written (in a temporary folder)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippet() -> str:
    text = README.read_text()
    section = text.split("## Using the library", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "no python block under 'Using the library'"
    return match.group(1)


def test_readme_library_snippet_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(_snippet(), "README.md", "exec"), ns)
    assert (tmp_path / "model.safetensors").is_file()
    proj, Y_new, mask = ns["proj"], ns["Y_new"], ns["mask"]
    mean = proj.mean.detach().numpy() if hasattr(proj.mean, "detach") else np.asarray(proj.mean)
    assert mean.shape == Y_new.shape and np.isfinite(mean).all()
    # the missing legs are filled in better than by the training mean
    fill = np.abs(mean[:, ~mask] - Y_new[:, ~mask]).mean()
    assert fill < np.abs(ns["Y"][:, ~mask].mean(0) - Y_new[:, ~mask]).mean()


def test_readme_has_no_broken_html_comment():
    text = README.read_text()
    assert text.count("<!--") == text.count("-->")
    assert text.count("## A short tour") == 1
