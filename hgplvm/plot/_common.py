"""What the latent and tree figures share: model state per training frame, label colours, options."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ..model import HGPLVM

SHADES = ("relative", "variance", "precision", None)

SHADE_LABEL = {
    "relative": "posterior / prior variance of the node's GP\n(0 = pinned by data, 1 = unknown)",
    "variance": "posterior variance of the node's GP\n(standardised target units$^2$)",
    "precision": "posterior precision of the node's GP\n(1 / standardised target units$^2$)",
}


def node_name(model: HGPLVM, node: str | None) -> str:
    if node is None:
        return model.spec.roots[0]
    if node not in model.nodes:
        raise ValueError(f"no node named {node!r}; nodes: {list(model.nodes)}")
    return node


def frame_rows(model: HGPLVM, name: str) -> np.ndarray:
    """Indices into the model's N training frames of the rows of node ``name`` (a root may cover a subset)."""
    rows = model.spec[name].rows
    return np.arange(model.num_frames) if rows is None else np.asarray(rows, dtype=np.int64)


def per_frame(model: HGPLVM, values: Any, what: str) -> np.ndarray | None:
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.ndim != 1 or arr.shape[0] != model.num_frames:
        raise ValueError(f"{what} must have one entry per training frame ({model.num_frames}), got shape {arr.shape}")
    return arr


def is_categorical(labels: np.ndarray) -> bool:
    return labels.dtype.kind not in "fc"


def category_colours(labels: np.ndarray | None, palette: Mapping[Any, Any] | None = None) -> dict[Any, Any] | None:
    """Label -> colour for categorical labels (first-seen order; ``palette`` overrides), else None.

    Built from the labels of *all* training frames, so that a category keeps its colour in every panel,
    including a root that covers only some of the frames.
    """
    import matplotlib as mpl

    if labels is None or not is_categorical(labels):
        return None
    cats = list(dict.fromkeys(labels.tolist()))
    pal = mpl.colormaps["tab10" if len(cats) <= 10 else "tab20"]
    out = {c: pal(i % pal.N) for i, c in enumerate(cats)}
    if palette:
        out.update({c: palette[c] for c in cats if c in palette})
    return out


def with_fields(cls: Any, given: Any, fields: dict[str, Any], func: str) -> Any:
    """``given`` (default ``cls()``) with ``fields`` replaced: the options may come as one object or as
    keywords."""
    bad = sorted(set(fields) - {f.name for f in dataclasses.fields(cls)})
    if bad:
        raise TypeError(f"{func}() got unexpected keyword arguments {bad}")
    if given is None:
        return cls(**fields)
    if not isinstance(given, cls):
        raise ValueError(f"{func}: style must be a {cls.__name__}, got {type(given).__name__}")
    return dataclasses.replace(given, **fields) if fields else given
