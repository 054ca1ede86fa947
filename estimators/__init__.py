"""estimators: where the motion prior (hgplvm) meets the skeleton.

Weighted fitting of a trained motion prior to noisy 3D joints (:func:`fit_to_joints`), the dog tree and
model bundle (:mod:`estimators.dog`), weights W1 * W2 * confidence (:mod:`estimators.weights`), the
simulated keypoint network and the evaluation protocol (:mod:`estimators.simulate`,
:mod:`estimators.evaluate`, :mod:`estimators.metrics`), baselines (:mod:`estimators.baselines`) and the
``hgplvm`` command line (:mod:`estimators.cli`). The keypoint frontend lives in
:mod:`estimators.frontend`.

>>> from estimators import DogModel, fit_to_joints                 # doctest: +SKIP
>>> model = DogModel.load("dog.safetensors")                       # doctest: +SKIP
>>> fit = fit_to_joints(model, joints, confidence)                  # doctest: +SKIP
>>> fit.write_bvh("fit.bvh")                                        # doctest: +SKIP
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._lazy import lazy_exports

#: public name -> submodule; imported on first use (keeps ``hgplvm --help`` free of torch)
_EXPORTS = {
    "DogModel": ".dog",
    "ModelBundleError": ".dog",
    "dog_tree_spec": ".dog",
    "procedural_motions": ".dog",
    "train_dog_model": ".dog",
    "FitOptions": ".fitting",
    "FitResult": ".fitting",
    "fit_to_joints": ".fitting",
    "NoiseModel": ".simulate",
    "simulate_network": ".simulate",
    "bone_weights": ".weights",
    "fitting_weights": ".weights",
    "joint_weights": ".weights",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs
    from .dog import DogModel, ModelBundleError, dog_tree_spec, procedural_motions, train_dog_model
    from .fitting import FitOptions, FitResult, fit_to_joints
    from .simulate import NoiseModel, simulate_network
    from .weights import bone_weights, fitting_weights, joint_weights

__all__ = [
    "DogModel",
    "ModelBundleError",
    "dog_tree_spec",
    "train_dog_model",
    "procedural_motions",
    "fit_to_joints",
    "FitOptions",
    "FitResult",
    "NoiseModel",
    "simulate_network",
    "joint_weights",
    "bone_weights",
    "fitting_weights",
]
