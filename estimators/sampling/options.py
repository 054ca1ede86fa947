"""Options of the samplers, frozen like :class:`estimators.fitting.FitOptions`.

- :class:`PosePosteriorOptions`: the pose posterior itself (noise model, what is sampled, model error);
- :class:`SamplerOptions`: the ensemble run (walkers, steps, burn-in, start, backend, seed), shared by
  :func:`~estimators.sampling.sample_pose_posterior` and :func:`~estimators.sampling.sample_latent_posterior`.

Both functions also take single fields as keywords (``sample_pose_posterior(..., steps=500, free="root")``);
:func:`split_overrides` sorts such keywords into the two.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from typing import Any

__all__ = ["PosePosteriorOptions", "SamplerOptions", "NOISE_MODELS", "MODEL_ERRORS", "split_overrides"]

#: Likelihoods of the pose posterior.
NOISE_MODELS = ("gaussian", "student_t")
#: Model-error terms of the pose posterior: none, or the leaf GPs' predictive variance, linearised.
MODEL_ERRORS = ("none", "gp")


@dataclass(frozen=True, eq=False)
class PosePosteriorOptions:
    """The pose posterior (see :mod:`estimators.sampling`).

    ``sigma``: noise scale per camera axis (m; default 20 mm on x and y, 40 mm on depth). ``noise``:
    ``"gaussian"`` or ``"student_t"`` (a per-joint 3-D t with ``df`` degrees of freedom). ``free``:
    ``"all"`` every node's latent (the tree as the prior) or ``"root"``. ``rotation``: ``"yaw"`` about
    ``up``, ``"full"`` any rotation, ``"fixed"`` the rigid transform held at the fit. ``tree_variance``
    (``free="all"``): ``"exact"`` internal nodes' predictive variances at the samples, ``"map"`` held at
    the MAP. ``model_error``: ``"none"``, ``"gp"``, a
    :class:`~estimators.sampling.ModelErrorCovariance` or a ``(3P, 3P)`` array. ``weights``:
    ``"confidence"``, ``"fit"`` (``W1 * W2 * confidence``) or a ``(T, P)`` array; ``shape``: also sample
    the dog shape coefficients (both used by :func:`~estimators.sampling.sample_pose_posterior`).
    """

    sigma: Any = (0.02, 0.02, 0.04)
    noise: str = "gaussian"
    df: float = 4.0
    free: str = "all"
    rotation: str = "yaw"
    tree_variance: str = "exact"
    model_error: Any = "none"
    up: Any = (0.0, 1.0, 0.0)
    weights: Any = "confidence"
    shape: bool = False


@dataclass(frozen=True, eq=False)
class SamplerOptions:
    """The ensemble run.

    ``walkers``: ensemble size (even, at least twice the parameters; default ``max(32, 2 n + 2)``).
    ``steps``: stored steps per walker (``thin_by`` moves each); ``burn``: stored steps discarded (default
    ``steps // 4``). ``moves``: emcee moves (default the stretch move). ``refine_iter``: L-BFGS iterations
    on the posterior from the start before sampling (0: start at the given mode); ``init_scale``:
    walkers start from ``N(mode, init_scale^2 * Laplace covariance)``. ``max_samples``: joint positions
    (pose) or decoded features (latent) are computed for at most this many post-burn samples per frame
    (thinned by half the median autocorrelation time). ``backend``: an HDF5 file for emcee's backend
    (needs h5py), written as ``<path>.partial`` while running and renamed when done. ``seed`` seeds the
    walkers' start and every sampler (one stream per frame).
    """

    walkers: int | None = None
    steps: int = 2000
    burn: int | None = None
    thin_by: int = 1
    moves: Any = None
    refine_iter: int = 50
    init_scale: float = 1.0
    max_samples: int = 2000
    backend: str | os.PathLike[str] | None = None
    seed: int = 0
    progress: bool = False


#: Former keyword names, still accepted.
_ALIASES = {"max_joint_samples": "max_samples", "max_feature_samples": "max_samples"}


def split_overrides(posterior: PosePosteriorOptions | None, sampler: SamplerOptions | None,
                    overrides: dict[str, Any], posterior_fields: bool = True,
                    ) -> tuple[PosePosteriorOptions, SamplerOptions]:
    """Apply keyword ``overrides`` to the two option records (each field name belongs to one of them);
    ``posterior_fields=False`` refuses the pose posterior's fields (the latent sampler has none)."""
    post = posterior or PosePosteriorOptions()
    samp = sampler or SamplerOptions()
    p_names = {f.name for f in fields(PosePosteriorOptions)} if posterior_fields else set()
    s_names = {f.name for f in fields(SamplerOptions)}
    p_kw, s_kw = {}, {}
    for k, v in overrides.items():
        k = _ALIASES.get(k, k)
        if k in s_names:
            s_kw[k] = v
        elif k in p_names:
            p_kw[k] = v
        else:
            known = sorted(s_names | p_names)
            raise TypeError(f"unknown sampling option {k!r}; known: {', '.join(known)}")
    return replace(post, **p_kw), replace(samp, **s_kw)
