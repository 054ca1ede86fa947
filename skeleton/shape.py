"""Bone lengths and a PCA shape model of dog skeletons.

A *bone* is the segment from a joint's parent to the joint (the root's bone has length 0), and then, for
a skeleton with end sites, the segment from each end site's parent joint to the end site. A skeleton with
``J`` joints and ``E`` end sites has ``B = J + E`` bones, named by its joint names and then its
end-site names (:attr:`skeleton.Skeleton.end_site_names`).

:class:`ShapeModel` is a PCA over the logarithms of bone-length ratios to a reference skeleton: a
skeleton with coefficients ``c`` (``K``, in standard deviations) has bone lengths

    ``lengths = reference_lengths * exp(mean_log_ratio + (c * sqrt(variances)) @ components)``

and the reference's bone directions. The coefficients' prior is a standard normal. Bones of length 0 in
the reference (the root, MANN's ``Spine``) stay 0.

The default dog model (:meth:`ShapeModel.default_dog`, fitted by :func:`fit_dog_shape_model`)
---------------------------------------------------------------------------------------------
It rests on exactly this:

- Data: mean bone lengths of 12 real dogs of 11 breeds (InterPet4D; Peng et al., arXiv 2607.10287, 2026,
  Fig. 6a; CC BY-NC 4.0), 20 keypoint-to-keypoint distances per dog. The "Bernese Puppy" row is an
  outlier (hip bones longer than its back) and is dropped: **11 dogs of 11 breeds** (Pomeranian, Shiba,
  Toy Poodle, Bernese Mountain Dog, Border Collie, Kooiker, Welsh Corgi, Kai Dog, Labrador, Golden
  Retriever, Miniature Schnauzer).
- The keypoints are surface landmarks (eyes, ear bases, nose, throat, withers, tail base, three points
  per leg), not joint centres, so their absolute lengths cannot be compared with a skeleton's; only the
  *ratios between dogs* are used. Left and right distances are averaged, and the 20 distances are
  pooled (mean of logs) into 9 measured groups (:data:`DOG_MEASUREMENT_GROUPS`): ``head`` (6 head
  distances), ``neck`` (throat-withers), ``back`` (withers-tail base), ``front_upper``
  (throat-front elbow), ``front_forearm`` (front elbow-knee), ``front_paw`` (front knee-paw),
  ``hind_upper`` (tail base-hind elbow), ``hind_shank`` (hind elbow-knee), ``hind_paw`` (hind knee-paw).
- Each dog's deviation from the 11-dog mean in log length per group is given to the reference
  skeleton's bones of that group (:data:`MANN_SHAPE_GROUPS`, :data:`RGBD_DOG_SHAPE_GROUPS`). Bones
  with no measurement (the tail, MANN's ``Tail`` offset from the hips) follow the overall size: the mean
  of the dog's nine group deviations. Assumed, not measured: that a landmark distance and the bones
  assigned to it scale alike; that the tail scales with size; the bone directions (all the reference's).
- This gives 11 synthetic skeletons; their PCA over log bone ratios (all bones weighted equally) is the
  model. Its mean is the reference skeleton itself (the data cannot place the reference dog among the
  11). 4 components by default: on the MANN bones they explain 91 %, 5 %, 3 % and 1 % of the variance
  (the first, overall size, lengthens every measured bone).

The shipped file ``skeleton/data/dog_shape_<skeleton>.json`` holds only these fitted parameters
(mean log ratios, components, variances) with the attribution; it is regenerated from the CSV by
``python bench/make_skeleton_data.py``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._atomic import atomic_write
from .skeleton import Skeleton

__all__ = [
    "bone_lengths",
    "bone_names",
    "ShapeModel",
    "DOG_MEASUREMENT_GROUPS",
    "MANN_SHAPE_GROUPS",
    "RGBD_DOG_SHAPE_GROUPS",
    "DOG_SHAPE_ATTRIBUTION",
    "read_dog_bone_lengths",
    "fit_dog_shape_model",
]

DOG_SHAPE_ATTRIBUTION = (
    "Shape variation fitted from the mean bone lengths of 11 dogs (12-dog table without the Bernese puppy) "
    "of InterPet4D: Peng, Song, Liao, Kitani, Koike, Wu, 'InterPet4D: A Multimodal 4D Human-Pet "
    "Interaction Dataset for Pet Motion Generation', arXiv 2607.10287 (2026), Fig. 6a. Data licence: "
    "CC BY-NC 4.0 (non-commercial use, attribution). Reference skeleton proportions: MANN dog "
    "(Zhang, Starke, Komura, Saito, SIGGRAPH 2018; CC BY-NC 4.0)."
)

#: Keypoint distances of the 12-dog table pooled per measured group (column prefixes of the CSV header).
DOG_MEASUREMENT_GROUPS: dict[str, tuple[str, ...]] = {
    "head": ("0-1", "0-2", "1-3", "2-4", "1-2", "0-5"),
    "neck": ("5-7",),
    "back": ("6-7",),
    "front_upper": ("5-8", "5-9"),
    "front_forearm": ("8-12", "9-13"),
    "front_paw": ("12-16", "13-17"),
    "hind_upper": ("6-10", "6-11"),
    "hind_shank": ("10-14", "11-15"),
    "hind_paw": ("14-18", "15-19"),
}

#: MANN bones (joint or end-site names) -> measured group; bones not listed follow the overall size.
MANN_SHAPE_GROUPS: dict[str, str] = {
    "Spine1": "back",  # hips -> chest
    "Neck": "back",  # chest -> base of the neck (withers)
    "LeftShoulder": "back",
    "RightShoulder": "back",
    "Head": "neck",
    "HeadSite": "head",
    "LeftArm": "front_upper",  # scapula
    "RightArm": "front_upper",
    "LeftForeArm": "front_upper",  # humerus
    "RightForeArm": "front_upper",
    "LeftHand": "front_forearm",  # radius / ulna
    "RightHand": "front_forearm",
    "LeftHandSite": "front_paw",
    "RightHandSite": "front_paw",
    "LeftUpLeg": "hind_upper",  # pelvis
    "RightUpLeg": "hind_upper",
    "LeftLeg": "hind_upper",  # femur
    "RightLeg": "hind_upper",
    "LeftFoot": "hind_shank",  # tibia
    "RightFoot": "hind_shank",
    "LeftFootSite": "hind_paw",
    "RightFootSite": "hind_paw",
}

#: RGBD-Dog bones -> measured group (joint names of the authors' 43-joint skeleton).
RGBD_DOG_SHAPE_GROUPS: dict[str, str] = {
    "spine01": "back",
    "spine02": "back",
    "neck01": "neck",
    "neck02": "neck",
    "neck03": "neck",
    "neck04": "neck",
    "head": "neck",
    "nose": "head",
    "lEarInner": "head",
    "lEarOuter": "head",
    "rEarInner": "head",
    "rEarOuter": "head",
    **{
        f"{s}{n}": g
        for s in ("l", "r")
        for n, g in (
            ("Shoulder", "back"),
            ("Arm", "front_upper"),
            ("Forearm", "front_upper"),
            ("Wrist", "front_forearm"),
            ("Hand", "front_paw"),
            ("Finger", "front_paw"),
            ("Leg", "hind_upper"),
            ("LowerLeg", "hind_upper"),
            ("Ankle", "hind_shank"),
            ("Foot", "hind_paw"),
            ("Toe", "hind_paw"),
        )
    },
}


# ---------------------------------------------------------------------------------------------- bones
def bone_names(skeleton: Skeleton) -> tuple[str, ...]:
    """The ``B = J + E`` bone names of a skeleton: its joint names, then its end-site names."""
    return tuple(skeleton.names) + tuple(skeleton.end_site_names)


def bone_lengths(x: Skeleton | np.ndarray | torch.Tensor, skeleton: Skeleton | None = None):
    """Bone lengths of a skeleton or of a set of 3D joints.

    Parameters
    ----------
    x
        A :class:`Skeleton` (then ``skeleton`` is not needed), or joint positions ``(..., J, 3)`` or
        ``(..., J + E, 3)`` (joints then end sites, as ``forward_kinematics(..., include_end_sites=True)``
        returns them), metres, numpy or torch.
    skeleton
        The skeleton whose parents define the bones of ``x`` when ``x`` is positions.

    Returns
    -------
    lengths
        For a skeleton, ``(J + E,)`` numpy (joints then end sites); for positions, ``(..., J)`` or
        ``(..., J + E)`` of the same array type as ``x`` (torch results are differentiable). The root's
        bone has length 0. Metres.
    """
    if isinstance(x, Skeleton):
        out = np.concatenate([x.bone_lengths(), x.end_site_lengths()])
        return out
    if skeleton is None:
        raise ValueError("bone_lengths of joint positions needs the skeleton (for its parents)")
    J, E = skeleton.num_joints, skeleton.num_end_sites
    n = x.shape[-2] if x.ndim >= 2 else -1
    if x.ndim < 2 or x.shape[-1] != 3 or n not in (J, J + E):
        raise ValueError(
            f"joint positions must have shape (..., {J}, 3) or (..., {J + E}, 3) for skeleton {skeleton!r}, "
            f"got {tuple(x.shape)}"
        )
    parents = np.concatenate([[0], skeleton.parents[1:], skeleton.end_site_parents])[:n]
    if isinstance(x, torch.Tensor):
        d = x - x[..., torch.as_tensor(parents, device=x.device), :]
        # sqrt with a safe gradient at 0 (the root)
        sq = (d * d).sum(-1)
        return torch.where(sq > 0, sq.clamp_min(1e-300).sqrt(), torch.zeros_like(sq))
    x = np.asarray(x, dtype=np.float64)
    return np.linalg.norm(x - x[..., parents, :], axis=-1)


# ---------------------------------------------------------------------------------------------- model
def _as_tensor(x: Any) -> tuple[torch.Tensor, bool]:
    if isinstance(x, torch.Tensor):
        return x, True
    return torch.tensor(np.asarray(x, dtype=np.float64)), False


def _like(a: np.ndarray, t: torch.Tensor) -> torch.Tensor:
    """A copy of numpy ``a`` as a tensor with ``t``'s dtype and device."""
    return torch.tensor(np.asarray(a), dtype=t.dtype if t.is_floating_point() else torch.float64, device=t.device)


@dataclass(frozen=True, eq=False)
class ShapeModel:
    """PCA over log bone-length ratios to a reference skeleton (see the module docstring).

    Parameters
    ----------
    reference
        The reference skeleton; its bone directions are kept, its lengths are the unit of the ratios.
    mean_log_ratio
        ``(B,)`` mean of ``log(lengths / reference_lengths)`` over the fitted skeletons (``B = J + E``).
    components
        ``(K, B)`` orthonormal rows: the principal directions of the log ratios.
    variances
        ``(K,)`` positive: the variance of the log ratios along each component.
    metadata
        Free JSON-serialisable information (source, attribution, fit details).

    Attributes
    ----------
    num_components, num_bones, bone_names, mean, reference_lengths
    """

    reference: Skeleton
    mean_log_ratio: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.reference, Skeleton):
            raise ValueError(f"reference must be a Skeleton, got {type(self.reference).__name__}")
        B = self.reference.num_joints + self.reference.num_end_sites
        mean = np.array(self.mean_log_ratio, dtype=np.float64).reshape(-1)
        comps = np.array(self.components, dtype=np.float64)
        var = np.array(self.variances, dtype=np.float64).reshape(-1)
        if mean.shape != (B,):
            raise ValueError(f"mean_log_ratio must have shape ({B},) (J + E bones), got {mean.shape}")
        if comps.ndim != 2 or comps.shape[1] != B:
            raise ValueError(f"components must have shape (K, {B}), got {comps.shape}")
        if var.shape != (comps.shape[0],):
            raise ValueError(f"variances must have shape ({comps.shape[0]},), got {var.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(comps)) and np.all(np.isfinite(var))):
            raise ValueError("shape model parameters must be finite")
        if np.any(var <= 0):
            raise ValueError(f"variances must be positive, got {var}")
        gram = comps @ comps.T
        if comps.shape[0] and np.abs(gram - np.eye(comps.shape[0])).max() > 1e-8:
            raise ValueError("components must have orthonormal rows")
        zero = bone_lengths(self.reference) <= 0
        if np.any(comps[:, zero] != 0) or np.any(mean[zero] != 0):
            raise ValueError("bones of length 0 in the reference (the root) must have zero mean and components")
        for a in (mean, comps, var):
            a.setflags(write=False)
        object.__setattr__(self, "mean_log_ratio", mean)
        object.__setattr__(self, "components", comps)
        object.__setattr__(self, "variances", var)
        object.__setattr__(self, "metadata", dict(self.metadata))

    # ------------------------------------------------------------------ construction
    @classmethod
    def fit(
        cls,
        skeletons: Sequence[Skeleton] | np.ndarray,
        reference: Skeleton | None = None,
        *,
        n_components: int | None = None,
        explained: float = 0.99,
        metadata: Mapping[str, Any] | None = None,
    ) -> ShapeModel:
        """Fit the PCA from several skeletons of one topology (or their bone lengths).

        Parameters
        ----------
        skeletons
            ``N >= 2`` skeletons with the reference's topology, or their bone lengths ``(N, J + E)`` metres.
        reference
            The reference skeleton (default: the first skeleton).
        n_components
            Number of components ``K`` (at most ``N - 1``); default: the fewest whose cumulative share of
            the variance reaches ``explained``.
        explained
            Share of variance to keep when ``n_components`` is None.
        metadata
            Stored with the model.
        """
        if isinstance(skeletons, np.ndarray):
            if reference is None:
                raise ValueError("fitting from bone lengths needs the reference skeleton")
            lengths = np.asarray(skeletons, dtype=np.float64)
        else:
            skeletons = list(skeletons)
            if not skeletons:
                raise ValueError("ShapeModel.fit needs at least two skeletons, got none")
            if reference is None:
                reference = skeletons[0]
            for i, s in enumerate(skeletons):
                if not isinstance(s, Skeleton) or not s.same_topology(reference):
                    raise ValueError(f"skeleton {i} does not have the reference's topology")
            lengths = np.stack([bone_lengths(s) for s in skeletons])
        ref = bone_lengths(reference)
        B = ref.shape[0]
        if lengths.ndim != 2 or lengths.shape[1] != B:
            raise ValueError(f"bone lengths must have shape (N, {B}), got {lengths.shape}")
        N = lengths.shape[0]
        if N < 2:
            raise ValueError(f"ShapeModel.fit needs at least two skeletons, got {N}")
        live = ref > 0
        bad = np.argwhere(~(np.isfinite(lengths) & ((lengths > 0) | ~live)))
        if bad.size:
            i, b = bad[0]
            raise ValueError(f"skeleton {i}: bone {b} has length {lengths[i, b]} (must be positive)")
        logr = np.zeros_like(lengths)
        logr[:, live] = np.log(lengths[:, live] / ref[live])
        mean = logr.mean(0)
        _, sv, vt = np.linalg.svd(logr - mean, full_matrices=False)
        var = sv**2 / (N - 1)
        keep = var > 1e-12 * max(var.max(), 1e-300)
        var, vt = var[keep], vt[keep]
        if var.size == 0:
            raise ValueError("the skeletons do not vary: nothing to fit")
        share = np.cumsum(var) / var.sum()
        if n_components is None:
            if not 0 < explained <= 1:
                raise ValueError(f"explained must be in (0, 1], got {explained}")
            k = int(np.searchsorted(share, explained - 1e-12) + 1)
        else:
            k = int(n_components)
            if not 1 <= k <= var.size:
                raise ValueError(f"n_components must be in [1, {var.size}] for these skeletons, got {n_components}")
        comps = vt[:k].copy()
        comps[:, ~live] = 0.0
        mean[~live] = 0.0
        for i in range(k):  # deterministic signs: positive total (growth), else largest entry positive
            tot = comps[i].sum()
            ref_val = tot if abs(tot) > 1e-8 else comps[i][np.argmax(np.abs(comps[i]))]
            if ref_val < 0:
                comps[i] = -comps[i]
        meta = dict(metadata or {})
        meta.setdefault("num_skeletons", int(N))
        meta["explained_variance_ratio"] = [float(v) for v in (var[:k] / var.sum())]
        return cls(reference, mean, comps, var[:k], meta)

    @classmethod
    def default_dog(cls, skeleton: str | Skeleton = "mann") -> ShapeModel:
        """The shipped dog shape model (see the module docstring) for ``"mann"`` or ``"rgbd_dog"``.

        ``skeleton`` may also be the reference :class:`Skeleton` itself (its bones must match the file's).
        """
        from . import dogs

        if isinstance(skeleton, Skeleton):
            ref = skeleton
            key = "mann" if skeleton.names == dogs.mann_skeleton().names else "rgbd_dog"
        elif skeleton in ("mann", "rgbd_dog"):
            key = skeleton
            ref = dogs.mann_skeleton() if key == "mann" else dogs.rgbd_dog_skeleton()
        else:
            raise ValueError(f"skeleton must be 'mann', 'rgbd_dog' or a Skeleton, got {skeleton!r}")
        text = resources.files("skeleton").joinpath("data", f"dog_shape_{key}.json").read_text()
        return cls.from_dict(json.loads(text), ref)

    # ------------------------------------------------------------------ properties
    @property
    def num_components(self) -> int:
        """Number of components ``K``."""
        return int(self.components.shape[0])

    @property
    def num_bones(self) -> int:
        """Number of bones ``B = J + E``."""
        return int(self.components.shape[1])

    @property
    def bone_names(self) -> tuple[str, ...]:
        """The ``B`` bone names (joints, then end sites)."""
        return bone_names(self.reference)

    @property
    def reference_lengths(self) -> np.ndarray:
        """``(B,)`` metres: the reference skeleton's bone lengths."""
        return bone_lengths(self.reference)

    @property
    def mean(self) -> Skeleton:
        """The mean skeleton (coefficients 0)."""
        return self.reconstruct(np.zeros(self.num_components))

    @property
    def mean_lengths(self) -> np.ndarray:
        """``(B,)`` metres: the mean skeleton's bone lengths."""
        return self.reference_lengths * np.exp(self.mean_log_ratio)

    # ------------------------------------------------------------------ maps
    def _check_coefficients(self, c: torch.Tensor) -> None:
        if c.ndim < 1 or c.shape[-1] != self.num_components:
            raise ValueError(f"coefficients must have shape (..., {self.num_components}), got {tuple(c.shape)}")

    def log_ratios(self, coefficients):
        """``(..., B)``: log bone-length ratios to the reference for coefficients ``(..., K)``.

        numpy in, numpy out; torch in, torch out (differentiable).
        """
        c, is_t = _as_tensor(coefficients)
        self._check_coefficients(c)
        out = _like(self.mean_log_ratio, c) + (c * _like(np.sqrt(self.variances), c)) @ _like(self.components, c)
        return out if is_t else out.numpy()

    def lengths(self, coefficients):
        """``(..., B)`` metres: bone lengths for coefficients ``(..., K)`` (numpy or differentiable torch)."""
        r, is_t = _as_tensor(self.log_ratios(coefficients))
        out = _like(self.reference_lengths, r) * torch.exp(r)
        return out if is_t else out.numpy()

    def offsets(self, coefficients, skeleton: Skeleton | None = None, include_end_sites: bool = False):
        """Rest offsets for coefficients ``(..., K)``: each bone of ``skeleton`` scaled by its ratio.

        Parameters
        ----------
        coefficients
            ``(..., K)`` in standard deviations, numpy or torch (then differentiable).
        skeleton
            The skeleton whose offsets are scaled (default: the reference).
        include_end_sites
            Also return the end sites' offsets, after the joints'.

        Returns
        -------
        offsets
            ``(..., J, 3)`` (or ``(..., J + E, 3)``) metres, the type of ``coefficients``.
        """
        sk = self._check_skeleton(skeleton)
        r, is_t = _as_tensor(self.log_ratios(coefficients))
        base = np.concatenate([sk.offsets, sk.end_site_offsets]) if include_end_sites else sk.offsets
        n = base.shape[0]
        out = _like(base, r) * torch.exp(r[..., :n]).unsqueeze(-1)
        return out if is_t else out.numpy()

    def reconstruct(self, coefficients) -> Skeleton:
        """The reference skeleton with the bone lengths of coefficients ``(K,)``."""
        return self.apply(self.reference, coefficients)

    def apply(self, skeleton: Skeleton, coefficients) -> Skeleton:
        """``skeleton`` (the reference's topology) with each offset scaled by the bone ratio of ``(K,)``.

        Applied to the reference this is :meth:`reconstruct`; applied to another skeleton of the same
        topology it scales that skeleton's bones by the same ratios.
        """
        sk = self._check_skeleton(skeleton)
        c = np.asarray(coefficients.detach().cpu() if isinstance(coefficients, torch.Tensor) else coefficients,
                       dtype=np.float64)
        if c.shape != (self.num_components,):
            raise ValueError(f"coefficients must have shape ({self.num_components},), got {c.shape}")
        ratio = np.exp(self.log_ratios(c))
        J = sk.num_joints
        return sk.with_offsets(sk.offsets * ratio[:J, None], sk.end_site_offsets * ratio[J:, None])

    def coefficients(self, lengths, mask=None):
        """Least-squares coefficients ``(..., K)`` of bone lengths ``(..., B)`` or ``(..., J)``.

        Minimises the squared error in log ratio over the bones that are positive in the reference and
        in ``mask`` (``(B,)`` or ``(J,)`` bool, default all). Exact inverse of :meth:`lengths` for lengths
        in the model's span. numpy or torch (differentiable).
        """
        L, is_t = _as_tensor(lengths)
        n = L.shape[-1] if L.ndim else -1
        J, B = self.reference.num_joints, self.num_bones
        if L.ndim < 1 or n not in (J, B):
            raise ValueError(f"lengths must have shape (..., {B}) or (..., {J}), got {tuple(L.shape)}")
        use = self.reference_lengths[:n] > 0
        if mask is not None:
            m = np.asarray(mask, dtype=bool).reshape(-1)
            if m.shape != (n,):
                raise ValueError(f"mask must have shape ({n},), got {m.shape}")
            use &= m
        idx = torch.as_tensor(np.flatnonzero(use), device=L.device)
        Lu = L[..., idx]
        if not isinstance(lengths, torch.Tensor) and np.any(np.asarray(Lu) <= 0):
            raise ValueError("bone lengths must be positive where the reference's are")
        ref = _like(self.reference_lengths[:n][use], L)
        r = torch.log(Lu / ref) - _like(self.mean_log_ratio[:n][use], L)
        basis = _like((self.components * np.sqrt(self.variances)[:, None])[:, :n][:, use], L)  # (K, U)
        pinv = torch.linalg.pinv(basis.T)  # (K, U)
        out = r @ pinv.T
        return out if is_t else out.numpy()

    def log_prior(self, coefficients):
        """Log density ``(...,)`` of coefficients ``(..., K)`` under the standard normal prior.

        numpy or torch (differentiable); includes the normalising constant.
        """
        c, is_t = _as_tensor(coefficients)
        self._check_coefficients(c)
        out = -0.5 * (c * c).sum(-1) - 0.5 * self.num_components * math.log(2 * math.pi)
        return out if is_t else out.numpy()

    def sample_coefficients(self, n: int, seed: int | np.random.Generator | None = None) -> np.ndarray:
        """``(n, K)`` coefficients drawn from the prior."""
        if int(n) != n or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n}")
        rng = np.random.default_rng(seed)
        return rng.standard_normal((int(n), self.num_components))

    def sample(self, n: int, seed: int | np.random.Generator | None = None) -> list[Skeleton]:
        """``n`` skeletons with coefficients drawn from the prior (seeded)."""
        return [self.reconstruct(c) for c in self.sample_coefficients(n, seed)]

    def _check_skeleton(self, skeleton: Skeleton | None) -> Skeleton:
        if skeleton is None:
            return self.reference
        if not isinstance(skeleton, Skeleton) or not skeleton.same_topology(self.reference):
            raise ValueError("the skeleton must have the shape model's reference topology")
        return skeleton

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of the parameters (the reference is stored as bone names + lengths)."""
        return {
            "format": "hgplvm.skeleton.ShapeModel",
            "version": 1,
            "bone_names": list(self.bone_names),
            "reference_lengths_m": [float(v) for v in self.reference_lengths],
            "mean_log_ratio": [float(v) for v in self.mean_log_ratio],
            "components": [[float(v) for v in row] for row in self.components],
            "variances": [float(v) for v in self.variances],
            "metadata": dict(self.metadata),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], reference: Skeleton, atol: float = 1e-9) -> ShapeModel:
        """Rebuild a model from :meth:`to_dict` output; ``reference`` must match the stored bones."""
        if data.get("format") != "hgplvm.skeleton.ShapeModel":
            raise ValueError(f"not a ShapeModel file (format {data.get('format')!r})")
        names = tuple(data["bone_names"])
        if names != bone_names(reference):
            raise ValueError(f"the reference's bones {bone_names(reference)} differ from the file's {names}")
        stored = np.asarray(data["reference_lengths_m"], dtype=np.float64)
        diff = np.abs(stored - bone_lengths(reference))
        if diff.max() > atol:
            b = int(np.argmax(diff))
            raise ValueError(
                f"reference bone {names[b]!r} is {bone_lengths(reference)[b]:.6f} m, the model's reference "
                f"{stored[b]:.6f} m; load with the model's reference and use apply() for other skeletons"
            )
        return cls(reference, data["mean_log_ratio"], data["components"], data["variances"], data.get("metadata", {}))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_dict` as JSON (atomically: a temporary file, then rename)."""
        write_json_atomic(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike[str], reference: Skeleton) -> ShapeModel:
        """Read a model written by :meth:`save`."""
        with open(path) as f:
            return cls.from_dict(json.load(f), reference)

    def __repr__(self) -> str:
        return f"ShapeModel({self.num_components} components over {self.num_bones} bones of {self.reference!r})"


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` via a temporary file in the same folder and a rename."""
    with atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")


# ---------------------------------------------------------------------------------------------- dog data
def read_dog_bone_lengths(path: str | os.PathLike[str], drop: Sequence[str] = ("Bernese Puppy",)):
    """Read the 12-dog bone-length table (``dog-shapes/bone_lengths_12_dogs_m.csv``).

    Parameters
    ----------
    path
        The CSV: a header ``breed, dog_id_if_known, "<i>-<j> (<name>-<name>)", ...`` and one row per dog.
    drop
        Breeds (first column) to leave out; by default the outlier "Bernese Puppy".

    Returns
    -------
    breeds
        ``tuple[str, ...]`` of the ``N`` dogs kept.
    columns
        ``tuple[str, ...]``: the keypoint pair of each distance, e.g. ``"5-7"``.
    lengths
        ``(N, 20)`` metres.
    """
    path = Path(path)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2 or len(rows[0]) < 3:
        raise ValueError(f"{path}: expected a header and rows of bone lengths")
    header = rows[0]
    columns = tuple(h.strip().split(" ")[0] for h in header[2:])
    breeds, values = [], []
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise ValueError(f"{path}, line {i}: {len(row)} fields, header has {len(header)}")
        if row[0] in drop:
            continue
        try:
            vals = [float(v) for v in row[2:]]
        except ValueError as exc:
            raise ValueError(f"{path}, line {i}: {exc}") from None
        if not all(v > 0 and math.isfinite(v) for v in vals):
            raise ValueError(f"{path}, line {i}: bone lengths must be positive")
        breeds.append(row[0])
        values.append(vals)
    missing = [d for d in drop if d not in {r[0] for r in rows[1:] if r}]
    if missing:
        raise ValueError(f"{path}: rows to drop not found: {missing}")
    return tuple(breeds), columns, np.array(values, dtype=np.float64)


def fit_dog_shape_model(
    csv_path: str | os.PathLike[str],
    reference: Skeleton,
    groups: Mapping[str, str],
    *,
    n_components: int = 4,
    reference_name: str = "",
) -> ShapeModel:
    """Fit the default dog shape model from the 12-dog table (the recipe of the module docstring).

    Parameters
    ----------
    csv_path
        ``dog-shapes/bone_lengths_12_dogs_m.csv``.
    reference
        The skeleton to map the variation onto (e.g. :func:`skeleton.dogs.mann_skeleton`).
    groups
        Bone name (joint or end site of ``reference``) -> measured group of :data:`DOG_MEASUREMENT_GROUPS`;
        bones not listed follow the overall size.
    n_components
        Number of components kept.
    reference_name
        Stored in the metadata.
    """
    breeds, columns, lengths = read_dog_bone_lengths(csv_path)
    names = bone_names(reference)
    unknown = sorted(set(groups) - set(names))
    if unknown:
        raise ValueError(f"groups name bones that the reference lacks: {unknown}")
    bad = sorted({g for g in groups.values() if g not in DOG_MEASUREMENT_GROUPS})
    if bad:
        raise ValueError(f"unknown measurement groups {bad}; known: {list(DOG_MEASUREMENT_GROUPS)}")
    logs = np.log(lengths)
    group_names = list(DOG_MEASUREMENT_GROUPS)
    G = np.stack(
        [logs[:, [columns.index(c) for c in DOG_MEASUREMENT_GROUPS[g]]].mean(1) for g in group_names], axis=1
    )
    dev = G - G.mean(0)  # (N, 9): each dog's log deviation from the 11-dog mean, per group
    size = dev.mean(1)  # overall size
    ref_len = bone_lengths(reference)
    per_bone = np.empty((len(breeds), len(names)))
    for b, name in enumerate(names):
        per_bone[:, b] = dev[:, group_names.index(groups[name])] if name in groups else size
    per_bone[:, ref_len <= 0] = 0.0
    dog_lengths = ref_len * np.exp(per_bone)
    meta = {
        "reference": reference_name,
        "attribution": DOG_SHAPE_ATTRIBUTION,
        "licence": "CC BY-NC 4.0",
        "dogs": list(breeds),
        "measurement_groups": {g: list(c) for g, c in DOG_MEASUREMENT_GROUPS.items()},
        "bone_groups": {n: groups.get(n, "size") for n, L in zip(names, ref_len, strict=True) if L > 0},
        "regenerate": "python bench/make_skeleton_data.py",
    }
    model = ShapeModel.fit(dog_lengths, reference, n_components=n_components, metadata=meta)
    return model
