"""Sphinx configuration of the API reference, built from the docstrings (offline; no network needed).

Build: ``python -m sphinx -W --keep-going -b html docs/api docs/_build/api`` (``.ci/run`` does this, with
warnings as errors). One page per package lists every public module (names without a leading underscore),
found when the build starts, so that a new module appears without editing these files.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import pkgutil
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", ".."))
sys.path.insert(0, ROOT)

project = "hgplvm"
author = "hgplvm developers"
copyright = "2026, hgplvm developers"
try:
    release = importlib.metadata.version("hgplvm")
except importlib.metadata.PackageNotFoundError:
    release = "unknown"

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon"]
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False
napoleon_use_ivar = True  # "Attributes" as fields: no second description of a documented property
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_inherit_docstrings = False  # torch base classes' docstrings cite torch's own labels
html_theme = "alabaster"
exclude_patterns = ["_build"]

#: package -> page title
PACKAGES = {
    "hgplvm": "the generic H-GPLVM library",
    "skeleton": "skeletons and motion",
    "estimators": "fitting, evaluation, sampling, the frontend, the command line",
}


def _write_pages() -> None:
    out = os.path.join(HERE, "generated")
    os.makedirs(out, exist_ok=True)
    for package, title in PACKAGES.items():
        pkg = importlib.import_module(package)
        names = sorted(m.name for m in pkgutil.walk_packages(pkg.__path__, package + ".")
                       if not any(part.startswith("_") for part in m.name.split(".")))
        packages = {package} | {m.name for m in pkgutil.walk_packages(pkg.__path__, package + ".") if m.ispkg}
        heading = f"{package}: {title}"
        lines = [heading, "=" * len(heading), ""]
        for name in [package, *names]:
            # a package's page shows its docstring only: its members are documented in their own modules
            lines += [name, "-" * len(name), "", f".. automodule:: {name}"]
            lines += ["   :no-members:", ""] if name in packages else [""]
        text = "\n".join(lines)
        path = os.path.join(out, f"{package}.rst")
        if not os.path.exists(path) or open(path).read() != text:
            with open(path, "w") as f:
                f.write(text)


_write_pages()
