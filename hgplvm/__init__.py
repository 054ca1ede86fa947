"""hgplvm: hierarchical Gaussian process latent variable models (Lawrence & Moore, 2007).

A tree of latent nodes, each an exact GP (gpytorch kernels) from its latent space to its targets: a leaf's
data columns, or its children's latents. Joint MAP training of every latent and hyperparameter, decoding
down the tree, projection of new (partial) data, and saving to safetensors.

>>> from hgplvm import TreeSpec, HGPLVM
>>> spec = TreeSpec.flat(num_columns=Y.shape[1], latent_dim=2)       # doctest: +SKIP
>>> model = HGPLVM(spec, Y); model.fit(max_iter=200)                  # doctest: +SKIP
"""

from __future__ import annotations

from .io import ModelFileError, ModelFileWarning
from .linalg import JitterWarning, NotPositiveDefiniteError
from .model import HGPLVM, Decoded
from .node import LatentNode
from .projection import Projection
from .spec import NodeSpec, SpecError, TreeSpec
from .training import FitState, TrainingWarning

__version__ = "0.1.0"

__all__ = [
    "HGPLVM",
    "TreeSpec",
    "NodeSpec",
    "SpecError",
    "LatentNode",
    "Decoded",
    "Projection",
    "FitState",
    "ModelFileError",
    "ModelFileWarning",
    "JitterWarning",
    "NotPositiveDefiniteError",
    "TrainingWarning",
]
