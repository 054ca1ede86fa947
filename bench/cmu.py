"""CMU subject 35 walk/jog (../shared/data/cmu/cmu35WalkJog.mat) and the body-part tree used by the
hgplvm benchmarks and tests.

Columns: the 62 channels in ASF bone order (degrees); we drop the root's three translation channels (not
angles: the model is about pose) and the six channels that are constant in this data (fingers/thumbs/toes),
which leaves 53 rotation channels in degrees. The tree follows the original H-GPLVM toolbox's body-part
hierarchy: legs (left, right) under a lower-body node; arms (left, right) under an arms node; arms, head and
abdomen under an upper-body node; lower and upper body under the root.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["CMU_PARTS", "load_cmu35", "cmu_tree_spec", "shared_data_dir"]

# 0-based channel ranges of the 62 channels of cmu35WalkJog.mat, which are in ASF bone order
# (root T 0-2, root R 3-5, lfemur..ltoes 6-12, rfemur..rtoes 13-19, lowerback..thorax 20-28,
# lowerneck..head 29-37, lclavicle..lthumb 38-49, rclavicle..rthumb 50-61)
CMU_PARTS = {
    "left_leg": list(range(6, 13)),
    "right_leg": list(range(13, 20)),
    "abdomen": list(range(3, 6)) + list(range(20, 29)),  # root rotation, lowerback, upperback, thorax
    "head": list(range(29, 38)),  # lowerneck, upperneck, head
    "left_arm": list(range(38, 50)),
    "right_arm": list(range(50, 62)),
}
LEAF_ORDER = ("left_leg", "right_leg", "left_arm", "right_arm", "head", "abdomen")


def shared_data_dir() -> Path:
    env = os.environ.get("HGPLVM_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


def load_cmu35(path: Path | None = None):
    """Return (Y, Ytest, columns, part_columns): Y (2644, 53), Ytest (169, 53), the kept channel indices
    into the 62 ASF channels, and each part's column indices into the kept 53 columns (leaf order)."""
    import scipy.io

    path = path or shared_data_dir() / "cmu" / "cmu35WalkJog.mat"
    d = scipy.io.loadmat(path)
    Y62, T62 = d["Y"].astype(np.float64), d["Ytest"].astype(np.float64)
    keep = [c for c in range(3, 62) if Y62[:, c].std() > 1e-9]
    pos = {c: i for i, c in enumerate(keep)}
    parts = {p: [pos[c] for c in CMU_PARTS[p] if c in pos] for p in LEAF_ORDER}
    return Y62[:, keep], T62[:, keep], keep, parts


def cmu_tree_spec(parts: dict[str, list[int]], latent_dim: int = 2, leaf_dim: int | None = None) -> dict:
    """The body-part tree as a spec dict (columns from ``load_cmu35``)."""
    leaf_dim = leaf_dim or latent_dim
    nodes = [{"name": p, "columns": parts[p], "latent_dim": leaf_dim} for p in LEAF_ORDER]
    nodes += [
        {"name": "legs", "children": ["left_leg", "right_leg"], "latent_dim": latent_dim},
        {"name": "arms", "children": ["left_arm", "right_arm"], "latent_dim": latent_dim},
        {"name": "upper_body", "children": ["arms", "head", "abdomen"], "latent_dim": latent_dim},
        {"name": "root", "children": ["legs", "upper_body"], "latent_dim": latent_dim},
    ]
    return {"nodes": nodes}


def pca_reconstruct(Ytrain: np.ndarray, Ynew: np.ndarray, q: int, mask: np.ndarray | None = None) -> np.ndarray:
    """PCA baseline: project new rows onto the first q principal axes of ``Ytrain`` by least squares on the
    observed columns (``mask`` (D,) True = observed), and reconstruct every column."""
    mu = Ytrain.mean(0)
    _, _, Vt = np.linalg.svd(Ytrain - mu, full_matrices=False)
    W = Vt[:q].T
    obs = np.ones(Ytrain.shape[1], bool) if mask is None else mask
    coef = np.linalg.lstsq(W[obs], (Ynew - mu)[:, obs].T, rcond=None)[0].T
    return coef @ W.T + mu


def rms(a: np.ndarray, b: np.ndarray, cols: np.ndarray | None = None) -> float:
    d = (np.asarray(a) - np.asarray(b)) if cols is None else (np.asarray(a) - np.asarray(b))[:, cols]
    return float(np.sqrt((d**2).mean()))
