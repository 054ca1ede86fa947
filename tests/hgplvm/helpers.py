"""Small seeded fixtures for the hgplvm tests."""

from __future__ import annotations

import numpy as np

from hgplvm import TreeSpec


def toy_data(n: int = 60, seed: int = 0) -> np.ndarray:
    """Two 'parts' driven by one phase: (n, 7)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, n)
    Y = np.c_[np.sin(t), np.cos(t), 0.5 * np.sin(2 * t), np.cos(t + 1), np.sin(t + 2), 0.3 * np.cos(2 * t), np.sin(3 * t)]
    return Y + 0.03 * rng.standard_normal(Y.shape)


def toy_tree(q: int = 2) -> TreeSpec:
    return TreeSpec.from_dict({
        "nodes": [
            {"name": "upper", "columns": [[0, 3]], "latent_dim": q},
            {"name": "lower", "columns": [[3, 7]], "latent_dim": q},
            {"name": "root", "children": ["upper", "lower"], "latent_dim": q},
        ]
    })
