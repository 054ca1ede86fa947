"""skeleton: skeletons and motion for hgplvm.

BVH and ASF/AMC input/output, rotation conversions in torch, batched differentiable forward kinematics
and the dog skeletons with their body-part partition. Lengths are metres everywhere.
Knows nothing of Gaussian processes.
"""

from __future__ import annotations

from . import dogs, rotations
from .asf_amc import read_amc_channels, read_asf_amc
from .bvh import read_bvh, write_bvh
from .errors import AcclaimError, BVHError, SkeletonFileError
from .kinematics import forward_kinematics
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
    "SkeletonFileError",
    "BVHError",
    "AcclaimError",
]
