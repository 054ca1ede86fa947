"""skeleton: skeletons and motion for hgplvm.

BVH and ASF/AMC input/output, rotation conversions in torch, batched differentiable forward kinematics
and the dog skeletons with their body-part partition. Lengths are metres everywhere.
Knows nothing of Gaussian processes.
"""

from __future__ import annotations

from . import dogs, features, gaits, rotations, shape
from .asf_amc import read_amc_channels, read_asf_amc
from .bvh import read_bvh, write_bvh
from .errors import AcclaimError, BVHError, SkeletonFileError
from .features import FeatureLayout
from .kinematics import forward_kinematics
from .shape import ShapeModel, bone_lengths
from .skeleton import Motion, Skeleton

__all__ = [
    "Skeleton",
    "Motion",
    "forward_kinematics",
    "read_bvh",
    "write_bvh",
    "read_asf_amc",
    "read_amc_channels",
    "rotations",
    "dogs",
    "features",
    "FeatureLayout",
    "shape",
    "ShapeModel",
    "bone_lengths",
    "gaits",
    "SkeletonFileError",
    "BVHError",
    "AcclaimError",
]
