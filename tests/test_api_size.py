"""The code stays small enough to read: no public function or method over 12 parameters or about 80
lines, no module of the three packages over 700 lines.

Public means: named in the ``__all__`` of a public module (no leading underscore in its path) of
``hgplvm``, ``skeleton`` or ``estimators``; for a class, its ``__init__`` and its methods without a
leading underscore. Parameters count everything but ``self``/``cls`` (``*args`` and ``**kwargs``
included); lines count the function's source without its docstring. The source is read with ``ast``
(nothing is imported), so the test takes a fraction of a second.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hgplvm", "skeleton", "estimators")
MAX_PARAMETERS = 12
MAX_LINES = 80

#: Functions still over a limit, with the reason; each entry must still be over (a stale entry fails too).
EXCEPTIONS: dict[str, str] = {
}


def _public_modules() -> list[Path]:
    out = []
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT)
            if not any(p.startswith("_") and p != "__init__.py" for p in rel.parts):
                out.append(rel)
    return out


def _all(tree: ast.Module) -> set[str]:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return set(ast.literal_eval(node.value))
    return set()


def _size(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> tuple[int, int]:
    a = fn.args
    names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
    names += [x.arg for x in (a.vararg, a.kwarg) if x is not None]
    params = len([n for n in names if n not in ("self", "cls")])
    lines = (fn.end_lineno or fn.lineno) - fn.lineno + 1
    first = fn.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        lines -= (first.end_lineno or first.lineno) - first.lineno + 1
    return params, lines


def _public_functions() -> dict[str, tuple[int, int]]:
    out: dict[str, tuple[int, int]] = {}
    for rel in _public_modules():
        tree = ast.parse((ROOT / rel).read_text(), filename=str(rel))
        names = _all(tree)
        for node in tree.body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name in names:
                out[f"{rel.as_posix()}:{node.name}"] = _size(node)
            elif isinstance(node, ast.ClassDef) and node.name in names:
                for m in node.body:
                    if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef)) and (
                            not m.name.startswith("_") or m.name == "__init__"):
                        out[f"{rel.as_posix()}:{node.name}.{m.name}"] = _size(m)
    return out


def test_the_walk_finds_the_public_api():
    found = _public_functions()
    # a few that must be there (a walk that finds nothing would pass the test below)
    for name in ("hgplvm/model.py:HGPLVM.__init__", "hgplvm/plot/tree.py:plot_tree", "skeleton/gaits.py:generate",
                 "estimators/fitting.py:fit_to_joints", "estimators/cli/__init__.py:main"):
        assert name in found, name
    assert len(found) > 200, len(found)


def test_no_public_function_over_12_parameters_or_80_lines():
    found = _public_functions()
    over = {k: v for k, v in found.items() if v[0] > MAX_PARAMETERS or v[1] > MAX_LINES}
    new = {k: f"{p} parameters, {n} lines" for k, (p, n) in over.items() if k not in EXCEPTIONS}
    assert not new, f"over {MAX_PARAMETERS} parameters or {MAX_LINES} lines (split it, or group options): {new}"
    stale = sorted(set(EXCEPTIONS) - set(over))
    assert not stale, f"no longer over a limit: remove from EXCEPTIONS: {stale}"


MAX_MODULE_LINES = 700


def test_no_module_over_700_lines():
    sizes = {rel.as_posix(): len((ROOT / rel).read_text().splitlines())
             for pkg in PACKAGES for rel in (f.relative_to(ROOT) for f in (ROOT / pkg).rglob("*.py"))}
    assert len(sizes) > 80, len(sizes)
    over = {k: n for k, n in sizes.items() if n > MAX_MODULE_LINES}
    assert not over, f"modules over {MAX_MODULE_LINES} lines (split by concept): {over}"
