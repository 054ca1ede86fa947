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
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeGuard

__all__ = ["NodeSpec", "TreeSpec", "SpecError", "KERNELS", "ROOT_PRIORS", "MAX_NODES", "MAX_INDICES"]

#: Kernels a node may name. "rbf" is ``ScaleKernel(RBFKernel(ard_num_dims=q))``; "rbf+linear" adds an ARD
#: linear kernel (useful for near-linear parts); "linear" is a scaled ARD linear kernel (probabilistic PCA).
KERNELS = ("rbf", "rbf+linear", "linear", "matern52")

#: Priors over the root latents: "normal" is N(0, I); "gp_time" is a GP over frame time stamps (per
#: sequence); "none" gives the plain likelihood (GPy's GPLVM objective).
ROOT_PRIORS = ("normal", "gp_time", "none")


class SpecError(ValueError):
    """A tree specification that cannot be used: bad JSON, bad types, a cycle, columns or rows that do not fit."""


#: Bounds on a spec read from untrusted text (a model file's header, a --tree argument): node count,
#: name length, latent dimension and the number of column or row indices a spec may list in all. A range
#: such as ``[0, 10**12]`` is refused before any index set is built.
MAX_NODES = 10_000
MAX_NAME_LENGTH = 200
MAX_LATENT_DIM = 1_000
MAX_INDICES = 1 << 22


def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _ranges_to_indices(columns: Any, where: str, limit: int | None = None, what: str = "column") -> tuple[int, ...]:
    """Indices from ``[start, stop)`` ranges and single integers; every index must be below ``limit``
    (the data width or height when known, else :data:`MAX_INDICES`), checked before a range is expanded."""
    bound = MAX_INDICES if limit is None else min(int(limit), MAX_INDICES)
    out: list[int] = []
    if _is_int(columns):
        columns = [columns]
    if not isinstance(columns, (list, tuple)):
        raise SpecError(f"{where}: {what}s must be a list of [start, stop) ranges or integers, got {columns!r:.80}")
    total = 0
    for item in columns:
        if isinstance(item, bool):
            raise SpecError(f"{where}: {what} index {item!r} is not an integer")
        if _is_int(item):
            start, stop = item, item + 1
        elif isinstance(item, (list, tuple)) and len(item) == 2 and all(_is_int(v) for v in item):
            start, stop = item
            if stop <= start:
                raise SpecError(f"{where}: empty or reversed {what} range [{start}, {stop})")
        else:
            raise SpecError(f"{where}: cannot read {what} entry {item!r:.80}; use an int or [start, stop)")
        if start < 0:
            raise SpecError(f"{where}: negative {what} index {start}")
        if stop > bound:
            if limit is not None and stop <= MAX_INDICES:
                raise SpecError(f"{where}: {what} {stop - 1} is out of range (the data have {limit} {what}s)")
            raise SpecError(f"{where}: {what} index {stop - 1} exceeds the limit of {bound} {what}s")
        total += stop - start
        if total > bound:
            raise SpecError(f"{where}: more than {bound} {what}s listed (a {what} listed twice?)")
        out.extend(range(start, stop))
    if len(set(out)) != len(out):
        raise SpecError(f"{where}: a {what} is listed twice in {columns!r:.80}")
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

    def __post_init__(self) -> None:
        # the same checks whether a node comes from JSON (:meth:`TreeSpec.from_dict`) or is built in code
        where = f"node {self.name!r:.80}"
        if not isinstance(self.name, str) or not self.name.isidentifier() or len(self.name) > MAX_NAME_LENGTH:
            raise SpecError(f"{where}: a name must be an identifier (letters, digits, underscores) of at most "
                            f"{MAX_NAME_LENGTH} characters")
        if not _is_int(self.latent_dim) or not 1 <= self.latent_dim <= MAX_LATENT_DIM:
            raise SpecError(f"{where}: 'latent_dim' must be an integer in [1, {MAX_LATENT_DIM}], got {self.latent_dim!r:.40}")
        if not isinstance(self.columns, tuple) or not all(_is_int(c) and c >= 0 for c in self.columns):
            raise SpecError(f"{where}: 'columns' must be a tuple of non-negative integers")
        if not isinstance(self.children, tuple) or not all(isinstance(c, str) for c in self.children):
            raise SpecError(f"{where}: 'children' must be a tuple of node names")
        if self.columns and self.children:
            raise SpecError(f"{where}: a node has either 'columns' (leaf) or 'children' (internal), not both")
        if not self.columns and not self.children:
            raise SpecError(f"{where}: a leaf must own at least one column (or list children)")
        if len(set(self.children)) != len(self.children):
            raise SpecError(f"{where}: a child is listed twice in {list(self.children)}")
        if len(set(self.columns)) != len(self.columns):
            raise SpecError(f"{where}: a column is listed twice")
        if self.kernel not in KERNELS:
            raise SpecError(f"{where}: unknown kernel {self.kernel!r:.40}; choose one of {KERNELS}")
        if self.noise is not None and (isinstance(self.noise, bool) or not isinstance(self.noise, (int, float))
                                       or not math.isfinite(self.noise) or not self.noise > 0):
            raise SpecError(f"{where}: fixed 'noise' must be a positive finite number, got {self.noise!r:.40}")
        if self.rows is not None:
            if not isinstance(self.rows, tuple) or not all(_is_int(r) and r >= 0 for r in self.rows):
                raise SpecError(f"{where}: 'rows' must be a tuple of non-negative frame indices")
            if not self.rows:
                raise SpecError(f"{where}: 'rows' is empty: a root must cover at least one frame (omit 'rows' "
                                "for all frames)")
            if len(set(self.rows)) != len(self.rows):
                raise SpecError(f"{where}: a frame is listed twice in 'rows'")
        if self.inducing is not None and (not _is_int(self.inducing) or self.inducing < 1):
            raise SpecError(f"{where}: 'inducing' must be a positive integer, got {self.inducing!r:.40}")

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


def _node_from_dict(d: Mapping[str, Any], index: int, num_columns: int | None = None,
                    num_rows: int | None = None) -> NodeSpec:
    where = f"node {index}"
    if not isinstance(d, Mapping):
        raise SpecError(f"{where}: expected a mapping, got {type(d).__name__}")
    name = d.get("name")
    if not isinstance(name, str) or not name:
        raise SpecError(f"{where}: 'name' must be a non-empty string, got {name!r:.80}")
    where = f"node {name!r:.80}"
    if not name.isidentifier() or len(name) > MAX_NAME_LENGTH:
        raise SpecError(f"{where}: names must be identifiers (letters, digits, underscores) of at most "
                        f"{MAX_NAME_LENGTH} characters")
    unknown = set(d) - _NODE_KEYS
    if unknown:
        raise SpecError(f"{where}: unknown keys {sorted(map(str, unknown))[:5]}; allowed: {sorted(_NODE_KEYS)}")
    q = d.get("latent_dim")
    if not _is_int(q) or not 1 <= q <= MAX_LATENT_DIM:
        raise SpecError(f"{where}: 'latent_dim' must be an integer in [1, {MAX_LATENT_DIM}], got {q!r:.40}")
    columns = _ranges_to_indices(d["columns"], where, num_columns) if d.get("columns") is not None else ()
    children = d.get("children")
    if children is None:
        children = ()
    if not isinstance(children, (list, tuple)) or not all(isinstance(c, str) for c in children):
        raise SpecError(f"{where}: 'children' must be a list of node names, got {children!r:.80}")
    children = tuple(children)
    if columns and children:
        raise SpecError(f"{where}: a node has either 'columns' (leaf) or 'children' (internal), not both")
    if not columns and not children:
        raise SpecError(f"{where}: a leaf must own at least one column (or list children)")
    if len(set(children)) != len(children):
        raise SpecError(f"{where}: a child is listed twice in {list(children)}")
    kernel = d.get("kernel", "rbf")
    if not isinstance(kernel, str) or kernel not in KERNELS:
        raise SpecError(f"{where}: unknown kernel {kernel!r:.40}; choose one of {KERNELS}")
    noise = d.get("noise")
    if noise is not None:
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not math.isfinite(noise) or not noise > 0:
            raise SpecError(f"{where}: fixed 'noise' must be a positive finite number, got {noise!r:.40}")
        noise = float(noise)
    rows = None
    if d.get("rows") is not None:
        rows = _ranges_to_indices(d["rows"], where + " rows", num_rows, what="row")
        if not rows:
            raise SpecError(f"{where}: 'rows' is empty: a root must cover at least one frame (omit 'rows' for all)")
    inducing = d.get("inducing")
    if inducing is not None and (not _is_int(inducing) or inducing < 1):
        raise SpecError(f"{where}: 'inducing' must be a positive integer, got {inducing!r:.40}")
    return NodeSpec(name, q, columns, children, kernel, noise, rows, inducing)


def _parents_of(nodes: tuple[NodeSpec, ...], by_name: Mapping[str, NodeSpec]) -> dict[str, list[str]]:
    """Node name -> the names of its parents; unknown children and self-loops refused."""
    parents: dict[str, list[str]] = {n.name: [] for n in nodes}
    for n in nodes:
        for c in n.children:
            if c not in by_name:
                raise SpecError(f"node {n.name!r}: unknown child {c!r}")
            if c == n.name:
                raise SpecError(f"node {n.name!r} lists itself as a child (cycle)")
            parents[c].append(n.name)
    return parents


def _check_acyclic(nodes: tuple[NodeSpec, ...], by_name: Mapping[str, NodeSpec]) -> None:
    """Refuse a cycle: iterative depth-first search with colours (a chain of thousands of nodes must not
    overflow the interpreter's stack)."""
    state: dict[str, int] = {}
    for start in nodes:
        if state.get(start.name):
            continue
        path: list[str] = [start.name]
        stack: list[Iterator[str]] = [iter(start.children)]
        state[start.name] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                stack.pop()
                state[path.pop()] = 2
                continue
            s = state.get(nxt, 0)
            if s == 1:
                cyc = path[path.index(nxt):] + [nxt]
                shown = " -> ".join(cyc) if len(cyc) <= 12 else " -> ".join(cyc[:6] + ["..."] + cyc[-5:])
                raise SpecError(f"cycle in tree spec: {shown}")
            if s == 0:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(by_name[nxt].children))


def _check_roots(nodes: tuple[NodeSpec, ...], by_name: Mapping[str, NodeSpec],
                 parents: Mapping[str, list[str]]) -> None:
    """At least one root; several parents only for roots that restrict 'rows'; roots with rows partition
    the frames."""
    roots = [n.name for n in nodes if not parents[n.name]]
    if not roots:
        raise SpecError("tree spec has no root (every node has a parent)")
    for n in nodes:
        ps = parents[n.name]
        if n.rows is not None and ps:
            raise SpecError(f"node {n.name!r}: only roots may restrict 'rows'")
        if len(ps) > 1:
            bad = [p for p in ps if parents[p] or by_name[p].rows is None]
            if bad:
                raise SpecError(
                    f"node {n.name!r} has several parents {ps}; that is allowed only for roots that "
                    f"each cover a subset of the frames ('rows'); {bad} do not"
                )
    with_rows = [r for r in roots if by_name[r].rows is not None]
    if with_rows and len(with_rows) != len(roots):
        raise SpecError(f"either every root restricts 'rows' or none does; {with_rows} do, {roots} are roots")
    if len(roots) > 1 and not with_rows:
        raise SpecError(
            f"several roots {roots} without 'rows': roots of one model must partition the frames"
        )
    seen: dict[int, str] = {}
    for r in with_rows:
        for i in by_name[r].rows or ():
            if i in seen:
                raise SpecError(f"frame {i} is covered by roots {seen[i]!r} and {r!r}")
            seen[i] = r
    # every descendant of a root must descend from all roots sharing it is not required; but each
    # non-root node must sit below roots whose rows together cover all frames (checked with N later).


def _check_columns(nodes: tuple[NodeSpec, ...], num_columns: int) -> None:
    """Every column 0 .. D-1 owned by exactly one leaf."""
    owner: dict[int, str] = {}
    for n in nodes:
        for col in n.columns:
            if col in owner:
                raise SpecError(f"column {col} is owned by both {owner[col]!r} and {n.name!r}")
            owner[col] = n.name
    if num_columns != len(owner):
        missing = sorted(set(range(num_columns)) - set(owner))
        raise SpecError(f"columns {missing[:10]} are owned by no leaf (columns must cover 0..D-1)")


@dataclass(frozen=True)
class TreeSpec:
    """A validated tree (or forest) of latent nodes.

    Build with :meth:`from_dict` / :meth:`from_json`; :meth:`to_dict` gives the same plain data back.
    Validation (all :class:`SpecError`, a ``ValueError``, naming the node): unknown child, a node that is its own ancestor
    (cycle), a non-root node with several parents unless those parents are roots partitioning the frames,
    overlapping leaf columns, columns that do not cover ``0 .. D-1`` exactly (checked against the data by
    :meth:`validate_columns`), latent dimensions below 1.
    """

    nodes: tuple[NodeSpec, ...]
    root_prior: str = "normal"
    _by_name: dict[str, NodeSpec] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.nodes, tuple) or not all(isinstance(n, NodeSpec) for n in self.nodes):
            raise SpecError("tree spec: 'nodes' must be a tuple of NodeSpec")
        if not self.nodes:
            raise SpecError("tree spec has no nodes")
        if len(self.nodes) > MAX_NODES:
            raise SpecError(f"tree spec has {len(self.nodes)} nodes; at most {MAX_NODES} are allowed")
        by_name: dict[str, NodeSpec] = {}
        for n in self.nodes:
            if n.name in by_name:
                raise SpecError(f"node {n.name!r} is defined twice")
            by_name[n.name] = n
        object.__setattr__(self, "_by_name", by_name)
        if not isinstance(self.root_prior, str) or self.root_prior not in ROOT_PRIORS:
            raise SpecError(f"unknown root_prior {self.root_prior!r}; choose one of {ROOT_PRIORS}")
        parents = _parents_of(self.nodes, by_name)
        _check_acyclic(self.nodes, by_name)
        _check_roots(self.nodes, by_name, parents)
        _check_columns(self.nodes, self.num_columns)
        object.__setattr__(self, "_parents", {k: tuple(v) for k, v in parents.items()})

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, num_columns: int | None = None,
                  num_rows: int | None = None) -> TreeSpec:
        """Build from ``{"nodes": [...], "root_prior": "normal"}``; nodes may also be a name -> node mapping.

        ``num_columns`` / ``num_rows``, when known (the data's width and height), bound the column and
        row indices before any index set is built; without them :data:`MAX_INDICES` bounds them.
        Raises :class:`SpecError` naming the node for anything wrong.
        """
        if not isinstance(d, Mapping):
            raise SpecError(f"tree spec must be a mapping, got {type(d).__name__}")
        unknown = set(d) - {"nodes", "root_prior"}
        if unknown:
            raise SpecError(f"tree spec: unknown keys {sorted(map(str, unknown))[:5]}; allowed: ['nodes', 'root_prior']")
        raw = d.get("nodes")
        if isinstance(raw, Mapping):
            if not all(isinstance(v, Mapping) for v in raw.values()):
                raise SpecError("tree spec: in the mapping form of 'nodes' every value must be a node mapping")
            raw = [{"name": k, **v} for k, v in raw.items()]
        if not isinstance(raw, (list, tuple)):
            raise SpecError("tree spec: 'nodes' must be a list of node mappings")
        if len(raw) > MAX_NODES:
            raise SpecError(f"tree spec has {len(raw)} nodes; at most {MAX_NODES} are allowed")
        nodes = tuple(_node_from_dict(n, i, num_columns, num_rows) for i, n in enumerate(raw))
        return cls(nodes, d.get("root_prior", "normal"))

    @classmethod
    def from_json(cls, text: str, **kwargs: Any) -> TreeSpec:
        """:meth:`from_dict` of JSON text (the same keywords)."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise SpecError(f"tree spec is not valid JSON: {e}") from None
        except RecursionError:
            raise SpecError("tree spec JSON is nested too deeply") from None
        return cls.from_dict(d, **kwargs)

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
        """Node names with every child before its parent (iterative: any depth)."""
        order: list[str] = []
        done: set[str] = set()
        for r in self.roots:
            if r in done:
                continue
            stack: list[tuple[str, Iterator[str]]] = [(r, iter(self[r].children))]
            while stack:
                name, kids = stack[-1]
                nxt = next(kids, None)
                if nxt is None:
                    stack.pop()
                    if name not in done:
                        done.add(name)
                        order.append(name)
                elif nxt not in done:
                    stack.append((nxt, iter(self[nxt].children)))
        return tuple(order)

    def top_down(self) -> tuple[str, ...]:
        return tuple(reversed(self.bottom_up()))

    def validate_columns(self, num_columns: int) -> None:
        """Check that the leaves' columns cover ``0 .. num_columns-1`` exactly once."""
        if self.num_columns != num_columns:
            raise SpecError(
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
                raise SpecError(f"root rows include frame {extra[0]} but Y has only {num_rows} rows")
            missing = sorted(set(range(num_rows)) - set(covered))
            raise SpecError(f"frames {missing[:10]} are covered by no root (roots' rows must partition them)")
