"""Sampling-based uncertainty: emcee posteriors over fitted poses and over projected latents.

Layout: :mod:`.options` (:class:`PosePosteriorOptions`, :class:`SamplerOptions`), :mod:`.results`
(:class:`PosteriorSamples`), :mod:`.model_error` (:class:`ModelErrorCovariance` and how it is measured),
:mod:`.posteriors` (:class:`PosePosterior`, :class:`LatentPosterior`), :mod:`.ensemble` (the lockstep
emcee engine, the mode and Laplace start) and :mod:`.samplers` (the two public functions).

Pose posterior (:func:`sample_pose_posterior`)
----------------------------------------------
For every frame independently, the parameters ``theta`` are the latent variables of the motion prior
(the root latent, ``free="root"``, or every node's latent, ``free="all"``), the rigid transform model
frame -> camera (a yaw angle about the up axis, ``rotation="yaw"``, or a rotation vector,
``rotation="full"``, both relative to the MAP rotation; and a translation) and, with ``shape=True``, the
coefficients of the dog shape model. Unnormalised log posterior::

    log p(theta | x) = sum_j W_j log N3(x_j; R FK(decode(z))_j + t, diag(sigma^2))      ("gaussian")
                     | sum_j W_j log t3_nu(x_j; ..., diag(sigma^2))                     ("student_t")
                     + log p(z)             root N(0, I); with free="all" every internal node's predictive
                                            density of its children's latents (the tree as a prior)
                     [+ log p(shape)]       standard normal over the shape coefficients
                     [+ log |J_Haar|]       rotation="full": the Haar measure in exponential coordinates

The translation and yaw have flat priors. ``W`` is the per-joint weight: ``weights="confidence"``
(default; 0 for a missing joint, so the sample is the posterior under the stated noise model),
``"fit"`` (``W1 * W2 * confidence`` as :func:`estimators.fitting.fit_to_joints` weights the joints;
a tempered likelihood, over-confident where ``W1 > 1``), or an explicit ``(T, P)`` array.
``sigma`` is the noise scale in metres per camera axis; ``nu`` (``df``) the Student-t degrees of freedom
of a per-joint 3-D t density.

With ``free="all"``, ``tree_variance="exact"`` evaluates each internal node's predictive variance at the
sampled latents (:meth:`hgplvm.HGPLVM.latent_log_prior`; ``O(n^2)`` per walker for ``n`` training
frames); ``"map"`` holds it at its value at the MAP latents (:class:`estimators.decoding.TreeDecoder`'s
``set_reference``, the fitting code's approximation; ``O(n)``).

Start: :func:`estimators.fitting.fit_to_joints` (``loss="squared"``, the given ``sigma``), refined on the
exact log posterior with :func:`hgplvm.optim.batched_lbfgs`; walkers are drawn from the Laplace
approximation at that mode (Hessian by central differences of the gradient), shrunk by ``init_scale``.

Model error
-----------
The decoded pose is not the true pose: taken as exact (``model_error="none"``) the posterior is
over-confident, most of all for occluded joints, which only the tree holds. ``model_error=`` a
:class:`ModelErrorCovariance` adds the prior's measured error in the points: its second moment on seen points is
added to the noise of the visible joints, and the true joints given the parameters are the conditional
Gaussian around the decoded pose (:meth:`PosePosterior.linearise`); a frame with one occlusion group
unseen uses the joint residual covariance of fits with that group hidden. Measure it **leave-clips-out**
(:func:`leave_clips_out_model_error`, the default of the bench and ``hgplvm sample``): fold models
trained like the model under test, each without some training clips, are fitted to the clips they left
out, so the error is the one on unseen clips; frames inside the training clips are much easier.

Latent posterior (:func:`sample_latent_posterior`)
--------------------------------------------------
For new feature rows ``y*`` (with an optional mask of observed columns)::

    log p(z | y*) = sum_leaves log N(y*_obs | mean_leaf(z_leaf), var_leaf(z_leaf))  + log p_tree(z)

the objective of :meth:`hgplvm.HGPLVM.project`, started around its MAP.

Sampling
--------
One :class:`emcee.EnsembleSampler` per frame with ``vectorize=True``. The samplers of all frames advance
in lockstep: every log-probability request of every frame's sampler is gathered and evaluated in **one**
batched float64 torch call without gradients (``T x walkers / 2`` rows per call). Results: the chains,
emcee's acceptance fractions and integrated autocorrelation times (``get_autocorr_time``; flagged when
the chain is shorter than 50 of them), effective sample sizes ``walkers * (steps - burn) / tau``, and
from a thinned set of samples the posterior of every joint: mean, 3x3 covariance, per-axis standard
deviation, credible ellipsoids (Mahalanobis radius from chi-square with 3 degrees of freedom) and
per-axis central intervals. An optional HDF5 backend (emcee's; needs ``h5py``, the ``sampling`` extra)
stores each frame's chain as a group ``frame_<t>`` of one file while it runs.
"""

from __future__ import annotations

import warnings
from typing import Any

from .ensemble import run_ensemble
from .model_error import (
    ModelErrorCovariance,
    estimate_model_error,
    leave_clips_out_folds,
    leave_clips_out_model_error,
)
from .options import MODEL_ERRORS, NOISE_MODELS, PosePosteriorOptions, SamplerOptions
from .posteriors import BatchedPosterior, LatentPosterior, PosePosterior
from .results import PosteriorSamples, credible_radius
from .samplers import sample_latent_posterior, sample_pose_posterior

__all__ = [
    "PosteriorSamples",
    "PosePosterior",
    "LatentPosterior",
    "BatchedPosterior",
    "PosePosteriorOptions",
    "SamplerOptions",
    "sample_pose_posterior",
    "sample_latent_posterior",
    "run_ensemble",
    "ModelErrorCovariance",
    "estimate_model_error",
    "leave_clips_out_model_error",
    "leave_clips_out_folds",
    "credible_radius",
    "NOISE_MODELS",
    "MODEL_ERRORS",
]


def __getattr__(name: str) -> Any:
    if name == "ModelError":
        warnings.warn("estimators.sampling.ModelError is deprecated: it is ModelErrorCovariance (a covariance, "
                      "not an exception)", DeprecationWarning, stacklevel=2)
        return ModelErrorCovariance
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
