"""estimators.frontend: the pluggable keypoint frontend of the RGBD-Dog pipeline.

From an RGBD image and a dog mask to camera-space 3D joints with confidences:

- :mod:`.camera`: pinhole intrinsics (Kinect v2 depth camera by default), projection, back-projection;
- :mod:`.crop`: the paper's crop to 256 x 256 and its exact inverse for points;
- :mod:`.depth`: the paper's depth normalisation to [0, 255] and its exact inverse;
- :mod:`.encoding`: network input and J_3D256 <-> camera space;
- :mod:`.hourglass`: the stacked hourglass with integral 3D decoding;
- :mod:`.render`, :mod:`.synthetic`: ellipsoid dogs ray cast in torch, random views, training data;
- :mod:`.train`: the training loop with safetensors checkpoints;
- :mod:`.protocol`: the ``Frontend`` protocol and its adapters (network, constant, file, noisy oracle);
- :mod:`.evaluate`: rendered test images -> frontend -> (fitting) -> MPJPE;
- :mod:`.fit`: :class:`PriorFit`, the H-GPLVM fit (:func:`estimators.fitting.fit_to_joints`) as the
  fitting stage, the frontend's confidences as weights, clip by clip.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._lazy import lazy_exports

#: public name -> submodule; imported on first use (keeps ``hgplvm --help`` free of torch)
_EXPORTS = {
    "KINECT_V2_DEPTH": ".camera",
    "PinholeCamera": ".camera",
    "CropTransform": ".crop",
    "crop_rgbd": ".crop",
    "crop_transform": ".crop",
    "DepthNormalisation": ".depth",
    "decode_joints": ".encoding",
    "encode_image": ".encoding",
    "encode_joints": ".encoding",
    "FrontendEvaluation": ".evaluate",
    "FrontendScores": ".evaluate",
    "evaluate_frontend": ".evaluate",
    "evaluate_frontends": ".evaluate",
    "score_joints": ".evaluate",
    "synthetic_truth": ".evaluate",
    "PriorFit": ".fit",
    "model_point_names": ".fit",
    "segments_of": ".fit",
    "HourglassConfig": ".hourglass",
    "StackedHourglass": ".hourglass",
    "decode_outputs": ".hourglass",
    "hourglass_loss": ".hourglass",
    "ConstantFrontend": ".protocol",
    "Frontend": ".protocol",
    "FrontendOutput": ".protocol",
    "HourglassFrontend": ".protocol",
    "NoisyOracleFrontend": ".protocol",
    "PrecomputedFrontend": ".protocol",
    "mann_limbs": ".protocol",
    "BodyModel": ".render",
    "mann_body": ".render",
    "Appearance": ".synthetic",
    "PosePool": ".synthetic",
    "SyntheticRGBD": ".synthetic",
    "ViewSampling": ".synthetic",
    "mann_poses": ".synthetic",
    "FrontendTrainer": ".train",
    "TrainConfig": ".train",
    "load_checkpoint": ".train",
    "save_checkpoint": ".train",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs
    from .camera import KINECT_V2_DEPTH, PinholeCamera
    from .crop import CropTransform, crop_rgbd, crop_transform
    from .depth import DepthNormalisation
    from .encoding import decode_joints, encode_image, encode_joints
    from .evaluate import (
        FrontendEvaluation,
        FrontendScores,
        evaluate_frontend,
        evaluate_frontends,
        score_joints,
        synthetic_truth,
    )
    from .fit import PriorFit, model_point_names, segments_of
    from .hourglass import HourglassConfig, StackedHourglass, decode_outputs, hourglass_loss
    from .protocol import (
        ConstantFrontend,
        Frontend,
        FrontendOutput,
        HourglassFrontend,
        NoisyOracleFrontend,
        PrecomputedFrontend,
        mann_limbs,
    )
    from .render import BodyModel, mann_body
    from .synthetic import Appearance, PosePool, SyntheticRGBD, ViewSampling, mann_poses
    from .train import FrontendTrainer, TrainConfig, load_checkpoint, save_checkpoint

__all__ = [
    "PinholeCamera",
    "KINECT_V2_DEPTH",
    "CropTransform",
    "crop_rgbd",
    "crop_transform",
    "DepthNormalisation",
    "encode_image",
    "encode_joints",
    "decode_joints",
    "HourglassConfig",
    "StackedHourglass",
    "decode_outputs",
    "hourglass_loss",
    "Frontend",
    "FrontendOutput",
    "HourglassFrontend",
    "ConstantFrontend",
    "PrecomputedFrontend",
    "NoisyOracleFrontend",
    "mann_limbs",
    "BodyModel",
    "mann_body",
    "PosePool",
    "ViewSampling",
    "Appearance",
    "SyntheticRGBD",
    "mann_poses",
    "TrainConfig",
    "FrontendTrainer",
    "save_checkpoint",
    "load_checkpoint",
    "evaluate_frontend",
    "evaluate_frontends",
    "PriorFit",
    "model_point_names",
    "segments_of",
    "FrontendEvaluation",
    "FrontendScores",
    "score_joints",
    "synthetic_truth",
]
