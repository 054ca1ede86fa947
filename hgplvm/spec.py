"""Tree specifications: the structure of an H-GPLVM as plain, JSON-able data.

A spec is a list of nodes. A *leaf* owns a set of data columns; an *internal* node has children, and its
GP targets are the concatenated latents of those children. Nodes without a parent are *roots*. Several roots
are allowed when each covers a subset of the frames (rows) and together they partition them, as in Lawrence
and Moore's walk/run demo, where a "walk" root and a "run" root sit above the same body-part tree.

Example
-------
>>> spec = TreeSpec.from_dict({
...     "nodes": [
...         {"name": "arms", "columns": [[0, 6]], "latent_dim": 2},
...         {"name": "legs", "columns": [[6, 12]], "latent_dim": 2},
...         {"name": "body", "children": ["arms", "legs"], "latent_dim": 2},
...     ]
... })
>>> spec.roots
('body',)

Columns are given as ``[start, stop)`` ranges, or single integers, or a mix: ``[[0, 6], 9, [12, 15]]``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["NodeSpec", "TreeSpec", "KERNELS", "ROOT_PRIORS"]

#: Kernels a node may name. "rbf" is ``ScaleKernel(RBFKernel(ard_num_dims=q))``; "rbf+linear" adds an ARD
#: linear kernel (useful for near-linear parts); "linear" is a scaled ARD linear kernel (probabilistic PCA).
KERNELS = ("rbf", "rbf+linear", "linear", "matern52")

#: Priors over the root latents: "normal" is N(0, I); "gp_time" is a GP over frame time stamps (per
#: sequence); "none" gives the plain likelihood (GPy's GPLVM objective).
ROOT_PRIORS = ("normal", "gp_time", "none")


def _ranges_to_indices(columns: Any, where: str) -> tuple[int, ...]:
    out: list[int] = []
    if isinstance(columns, int):
        columns = [columns]
    if not isinstance(columns, Sequence) or isinstance(columns, str):
        raise ValueError(f"{where}: 'columns' must be a list of [start, stop) ranges or integers, got {columns!r}")
    for item in columns:
        if isinstance(item, bool):
            raise ValueError(f"{where}: column index {item!r} is not an integer")
        if isinstance(item, int):
            out.append(item)
        elif isinstance(item, Sequence) and len(item) == 2 and all(isinstance(v, int) for v in item):
            start, stop = item
            if stop <= start:
                raise ValueError(f"{where}: empty or reversed column range [{start}, {stop})")
            out.extend(range(start, stop))
        else:
            raise ValueError(f"{where}: cannot read column entry {item!r}; use an int or [start, stop)")
    if any(c < 0 for c in out):
        raise ValueError(f"{where}: negative column index in {columns!r}")
    if len(set(out)) != len(out):
        raise ValueError(f"{where}: a column is listed twice in {columns!r}")
    return tuple(out)


def _indices_to_ranges(indices: Sequence[int]) -> list[list[int]]:
    ranges: list[list[int]] = []
    for c in indices:
        if ranges and ranges[-1][1] == c:
            ranges[-1][1] = c + 1
        else:
            ranges.append([c, c + 1])
    return ranges


@dataclass(frozen=True)
class NodeSpec:
    """One node of the tree.

    Parameters
    ----------
    name : str
        Unique node name (used as the key in ``state_dict`` and everywhere a node is addressed).
    latent_dim : int
        Dimension q of the node's latent space (>= 1).
    columns : tuple of int
        Data columns a leaf owns (empty for internal nodes).
    children : tuple of str
        Child node names (empty for leaves). The node's GP targets are the children's latents, in this order.
    kernel : str
        One of :data:`KERNELS`.
    noise : float or None
        Fixed noise variance of the node's GP; None learns it (positive, with a floor).
    rows : tuple of int or None
        Only for roots: the frames this root covers (None = all). Roots with rows must partition the frames.
    inducing : int or None
        Reserved for sparse nodes (number of inducing points); None = exact GP.
    """

    name: str
    latent_dim: int
    columns: tuple[int, ...] = ()
    children: tuple[str, ...] = ()
    kernel: str = "rbf"
    noise: float | None = None
    rows: tuple[int, ...] | None = None
    inducing: int | None = None

    @property
    def is_leaf(self) -> bool:
        return not self.children

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "latent_dim": self.latent_dim}
        if self.columns:
            d["columns"] = _indices_to_ranges(self.columns)
        if self.children:
            d["children"] = list(self.children)
        if self.kernel != "rbf":
            d["kernel"] = self.kernel
        if self.noise is not None:
            d["noise"] = self.noise
        if self.rows is not None:
            d["rows"] = _indices_to_ranges(self.rows)
        if self.inducing is not None:
            d["inducing"] = self.inducing
        return d


_NODE_KEYS = {"name", "latent_dim", "columns", "children", "kernel", "noise", "rows", "inducing"}


def _node_from_dict(d: Mapping[str, Any], index: int) -> NodeSpec:
    where = f"node {index}"
    if not isinstance(d, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(d).__name__}")
    name = d.get("name")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}: 'name' must be a non-empty string, got {name!r}")
    where = f"node {name!r}"
    if not name.isidentifier():
        raise ValueError(f"{where}: names must be identifiers (letters, digits, underscores)")
    unknown = set(d) - _NODE_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; allowed: {sorted(_NODE_KEYS)}")
    q = d.get("latent_dim")
    if isinstance(q, bool) or not isinstance(q, int) or q < 1:
        raise ValueError(f"{where}: 'latent_dim' must be an integer >= 1, got {q!r}")
    columns = _ranges_to_indices(d["columns"], where) if d.get("columns") is not None else ()
    children = d.get("children") or ()
    if isinstance(children, str) or not all(isinstance(c, str) for c in children):
        raise ValueError(f"{where}: 'children' must be a list of node names, got {children!r}")
    children = tuple(children)
    if columns and children:
        raise ValueError(f"{where}: a node has either 'columns' (leaf) or 'children' (internal), not both")
    if not columns and not children:
        raise ValueError(f"{where}: a leaf must own at least one column (or list children)")
    if len(set(children)) != len(children):
        raise ValueError(f"{where}: a child is listed twice in {list(children)}")
    kernel = d.get("kernel", "rbf")
    if kernel not in KERNELS:
        raise ValueError(f"{where}: unknown kernel {kernel!r}; choose one of {KERNELS}")
    noise = d.get("noise")
    if noise is not None:
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not noise > 0:
            raise ValueError(f"{where}: fixed 'noise' must be a positive number, got {noise!r}")
        noise = float(noise)
    rows = _ranges_to_indices(d["rows"], where + " rows") if d.get("rows") is not None else None
    inducing = d.get("inducing")
    if inducing is not None and (isinstance(inducing, bool) or not isinstance(inducing, int) or inducing < 1):
        raise ValueError(f"{where}: 'inducing' must be a positive integer, got {inducing!r}")
    return NodeSpec(name, q, columns, children, kernel, noise, rows, inducing)


@dataclass(frozen=True)
class TreeSpec:
    """A validated tree (or forest) of latent nodes.

    Build with :meth:`from_dict` / :meth:`from_json`; :meth:`to_dict` gives the same plain data back.
    Validation (all :class:`ValueError`, naming the node): unknown child, a node that is its own ancestor
    (cycle), a non-root node with several parents unless those parents are roots partitioning the frames,
    overlapping leaf columns, columns that do not cover ``0 .. D-1`` exactly (checked against the data by
    :meth:`validate_columns`), latent dimensions below 1.
    """

    nodes: tuple[NodeSpec, ...]
    root_prior: str = "normal"
    _by_name: dict[str, NodeSpec] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.nodes:
            raise ValueError("tree spec has no nodes")
        by_name: dict[str, NodeSpec] = {}
        for n in self.nodes:
            if n.name in by_name:
                raise ValueError(f"node {n.name!r} is defined twice")
            by_name[n.name] = n
        object.__setattr__(self, "_by_name", by_name)
        if self.root_prior not in ROOT_PRIORS:
            raise ValueError(f"unknown root_prior {self.root_prior!r}; choose one of {ROOT_PRIORS}")
        parents: dict[str, list[str]] = {n.name: [] for n in self.nodes}
        for n in self.nodes:
            for c in n.children:
                if c not in by_name:
                    raise ValueError(f"node {n.name!r}: unknown child {c!r}")
                if c == n.name:
                    raise ValueError(f"node {n.name!r} lists itself as a child (cycle)")
                parents[c].append(n.name)
        # cycles: depth-first search with colours
        state: dict[str, int] = {}

        def visit(name: str, path: list[str]) -> None:
            s = state.get(name, 0)
            if s == 1:
                cyc = path[path.index(name):] + [name]
                raise ValueError(f"cycle in tree spec: {' -> '.join(cyc)}")
            if s == 2:
                return
            state[name] = 1
            for c in by_name[name].children:
                visit(c, path + [name])
            state[name] = 2

        for n in self.nodes:
            visit(n.name, [])
        roots = [n.name for n in self.nodes if not parents[n.name]]
        if not roots:
            raise ValueError("tree spec has no root (every node has a parent)")
        for n in self.nodes:
            ps = parents[n.name]
            if n.rows is not None and ps:
                raise ValueError(f"node {n.name!r}: only roots may restrict 'rows'")
            if len(ps) > 1:
                bad = [p for p in ps if parents[p] or by_name[p].rows is None]
                if bad:
                    raise ValueError(
                        f"node {n.name!r} has several parents {ps}; that is allowed only for roots that "
                        f"each cover a subset of the frames ('rows'); {bad} do not"
                    )
        with_rows = [r for r in roots if by_name[r].rows is not None]
        if with_rows and len(with_rows) != len(roots):
            raise ValueError(f"either every root restricts 'rows' or none does; {with_rows} do, {roots} are roots")
        if len(roots) > 1 and not with_rows:
            raise ValueError(
                f"several roots {roots} without 'rows': roots of one model must partition the frames"
            )
        if with_rows:
            seen: dict[int, str] = {}
            for r in with_rows:
                for i in by_name[r].rows or ():
                    if i in seen:
                        raise ValueError(f"frame {i} is covered by roots {seen[i]!r} and {r!r}")
                    seen[i] = r
            # every descendant of a root must descend from all roots sharing it is not required; but each
            # non-root node must sit below roots whose rows together cover all frames (checked with N later).
        owner: dict[int, str] = {}
        for n in self.nodes:
            for c in n.columns:
                if c in owner:
                    raise ValueError(f"column {c} is owned by both {owner[c]!r} and {n.name!r}")
                owner[c] = n.name
        if self.num_columns != len(owner):
            missing = sorted(set(range(self.num_columns)) - set(owner))
            raise ValueError(f"columns {missing[:10]} are owned by no leaf (columns must cover 0..D-1)")
        object.__setattr__(self, "_parents", {k: tuple(v) for k, v in parents.items()})

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TreeSpec:
        """Build from ``{"nodes": [...], "root_prior": "normal"}``; nodes may also be a name -> node mapping."""
        if not isinstance(d, Mapping):
            raise ValueError(f"tree spec must be a mapping, got {type(d).__name__}")
        unknown = set(d) - {"nodes", "root_prior"}
        if unknown:
            raise ValueError(f"tree spec: unknown keys {sorted(unknown)}; allowed: ['nodes', 'root_prior']")
        raw = d.get("nodes")
        if isinstance(raw, Mapping):
            raw = [{"name": k, **v} for k, v in raw.items()]
        if not isinstance(raw, Iterable) or isinstance(raw, (str, bytes)):
            raise ValueError("tree spec: 'nodes' must be a list of node mappings")
        nodes = tuple(_node_from_dict(n, i) for i, n in enumerate(raw))
        return cls(nodes, d.get("root_prior", "normal"))

    @classmethod
    def from_json(cls, text: str) -> TreeSpec:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"tree spec is not valid JSON: {e}") from None
        return cls.from_dict(d)

    @classmethod
    def flat(cls, num_columns: int, latent_dim: int, *, name: str = "root", kernel: str = "rbf",
             root_prior: str = "normal") -> TreeSpec:
        """A single-node GPLVM over all columns (the baseline)."""
        return cls((NodeSpec(name, latent_dim, tuple(range(num_columns)), kernel=kernel),), root_prior)

    def to_dict(self) -> dict[str, Any]:
        return {"nodes": [n.to_dict() for n in self.nodes], "root_prior": self.root_prior}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    # ------------------------------------------------------------------ queries
    def __getitem__(self, name: str) -> NodeSpec:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no node named {name!r}; nodes: {list(self._by_name)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n.name for n in self.nodes)

    @property
    def roots(self) -> tuple[str, ...]:
        return tuple(n for n, ps in self._parents.items() if not ps)  # type: ignore[attr-defined]

    @property
    def leaves(self) -> tuple[str, ...]:
        return tuple(n.name for n in self.nodes if n.is_leaf)

    def parents(self, name: str) -> tuple[str, ...]:
        return self._parents[self[name].name]  # type: ignore[attr-defined]

    @property
    def num_columns(self) -> int:
        cols = [c for n in self.nodes for c in n.columns]
        return max(cols) + 1 if cols else 0

    def bottom_up(self) -> tuple[str, ...]:
        """Node names with every child before its parent."""
        order: list[str] = []
        done: set[str] = set()

        def visit(name: str) -> None:
            if name in done:
                return
            for c in self[name].children:
                visit(c)
            done.add(name)
            order.append(name)

        for r in self.roots:
            visit(r)
        return tuple(order)

    def top_down(self) -> tuple[str, ...]:
        return tuple(reversed(self.bottom_up()))

    def validate_columns(self, num_columns: int) -> None:
        """Check that the leaves' columns cover ``0 .. num_columns-1`` exactly once."""
        if self.num_columns != num_columns:
            raise ValueError(
                f"tree spec's leaves own columns 0..{self.num_columns - 1} but Y has {num_columns} columns"
            )

    def validate_rows(self, num_rows: int) -> None:
        """Check that roots with 'rows' partition ``0 .. num_rows-1``."""
        rooted = [self[r] for r in self.roots if self[r].rows is not None]
        if not rooted:
            return
        covered = sorted(i for r in rooted for i in (r.rows or ()))
        if covered != list(range(num_rows)):
            extra = [i for i in covered if i >= num_rows]
            if extra:
                raise ValueError(f"root rows include frame {extra[0]} but Y has only {num_rows} rows")
            missing = sorted(set(range(num_rows)) - set(covered))
            raise ValueError(f"frames {missing[:10]} are covered by no root (roots' rows must partition them)")
