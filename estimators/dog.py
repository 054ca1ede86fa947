"""The dog motion prior: the tree spec of RGBD-Dog's Figure 14 over a feature layout, training data and
the model bundle that ties an H-GPLVM to its skeleton.

Tree (RGBD-Dog, Fig. 14)::

    root (X9) -- tail (X1)
              -- legs (X8) -- back_left_leg (X2), front_left_leg (X3), back_right_leg (X4), front_right_leg (X5)
              -- spine (X6)
              -- head (X7)

A :class:`DogModel` is what the fitting code consumes: a trained motion prior (an :class:`hgplvm.HGPLVM`
of any tree, or a :class:`estimators.baselines.PCAPrior`) plus the :class:`skeleton.features.FeatureLayout`
that turns its feature columns into poses. It saves to one safetensors file: the model's own file
(readable by :meth:`hgplvm.HGPLVM.load` alone) with the skeleton and layout added to its JSON header
under the key ``"estimators"``.
"""

from __future__ import annotations

import functools
import json
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hgplvm import HGPLVM, ModelFileWarning, TreeSpec
from hgplvm.atomic import atomic_write
from hgplvm.io import digest, to_safetensors
from skeleton import Motion, Skeleton, dogs, read_bvh
from skeleton.features import DOG_LEAF_ORDER, FeatureLayout

from .baselines import PCAPrior

__all__ = [
    "DOG_TREE",
    "TrainOptions",
    "dog_tree_spec",
    "flat_spec",
    "DogModel",
    "ModelBundleError",
    "parts_for_skeleton",
    "w1_for_skeleton",
    "bvh_files",
    "read_motions",
    "training_frames",
    "train_dog_model",
    "procedural_motions",
]

#: Internal nodes of the dog tree and their children (leaves are the seven parts).
DOG_TREE: dict[str, tuple[str, ...]] = {
    "legs": dogs.LEGS,
    "root": ("tail", "legs", "spine", "head"),
}

_BUNDLE_KEY = "estimators"
_BUNDLE_VERSION = 1
#: Header key of the model error stored with the model (``ModelErrorCovariance.to_header``); optional.
_MODEL_ERROR_KEY = "estimators.model_error"


class ModelBundleError(ValueError):
    """A model file lacks the skeleton/layout information, or it does not match the request."""


def dog_tree_spec(
    layout: FeatureLayout,
    latent_dims: int | Mapping[str, int] = 3,
    *,
    root_prior: str = "normal",
) -> TreeSpec:
    """The 9-node dog tree over a feature layout's part columns.

    Parameters
    ----------
    layout
        A layout whose parts are exactly the dog leaves (``skeleton.features.DOG_LEAF_ORDER``).
    latent_dims
        One latent dimension for every node, or a mapping node name -> q; nodes not named get 3.
        Node names: the seven leaves, ``"legs"`` and ``"root"``.
    root_prior
        ``"normal"`` (default), ``"gp_time"`` or ``"none"``.
    """
    if set(layout.part_columns) != set(DOG_LEAF_ORDER):
        raise ValueError(f"layout parts must be the dog leaves {list(DOG_LEAF_ORDER)}, got {list(layout.part_columns)}")
    names = list(DOG_LEAF_ORDER) + list(DOG_TREE)
    if isinstance(latent_dims, Mapping):
        unknown = set(latent_dims) - set(names)
        if unknown:
            raise ValueError(f"latent_dims names unknown nodes {sorted(unknown)}; nodes: {names}")
        q = {n: int(latent_dims.get(n, 3)) for n in names}
    else:
        q = {n: int(latent_dims) for n in names}
    nodes: list[dict[str, Any]] = []
    for leaf in DOG_LEAF_ORDER:
        start, stop = layout.part_columns[leaf]
        if stop <= start:
            raise ValueError(f"part {leaf!r} has no feature columns")
        nodes.append({"name": leaf, "latent_dim": q[leaf], "columns": [[start, stop]]})
    for name, children in DOG_TREE.items():
        nodes.append({"name": name, "latent_dim": q[name], "children": list(children)})
    return TreeSpec.from_dict({"nodes": nodes, "root_prior": root_prior})


def flat_spec(layout: FeatureLayout, latent_dim: int, *, root_prior: str = "normal") -> TreeSpec:
    """A one-node GPLVM over all of the layout's columns (the flat baseline)."""
    return TreeSpec.flat(layout.num_columns, latent_dim, root_prior=root_prior)


def parts_for_skeleton(sk: Skeleton) -> dict[str, tuple[str, ...]]:
    """The dog part partition of a known dog skeleton (MANN or RGBD-Dog without ears)."""
    if sk.names == _builtin_names("mann"):
        return dict(dogs.MANN_PARTS)
    if sk.names == _builtin_names("rgbd"):
        return dogs.rgbd_dog_parts(include_ears=False)
    raise ValueError(
        f"no built-in part partition for a skeleton with joints {list(sk.names)[:5]}...; pass parts=..."
    )


@functools.cache
def _builtin_names(which: str) -> Any:
    """The joint names of the built-in dog skeletons (built once: every fit call asks)."""
    return (dogs.mann_skeleton() if which == "mann" else dogs.rgbd_dog_skeleton()).names


def w1_for_skeleton(sk: Skeleton, include_end_sites: bool) -> np.ndarray:
    """Per-point weights W1 ``(J,)`` or ``(J + E,)``: the dog definitions, or ones for other skeletons."""
    n = sk.num_joints + (sk.num_end_sites if include_end_sites else 0)
    if sk.names == _builtin_names("mann"):
        w = dogs.mann_w1(include_end_sites=include_end_sites)
        if w.shape[0] == n:
            return w
    if sk.names == _builtin_names("rgbd"):
        w = dogs.rgbd_dog_w1()
        if include_end_sites:
            w = np.concatenate([w, np.ones(sk.num_end_sites)])
        return w
    return np.ones(n)


# ---------------------------------------------------------------------------------------------- data
def bvh_files(paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[Path]:
    """BVH files of files and folders (a folder gives its ``*.bvh`` in name order)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.bvh"))
            if not found:
                raise ValueError(f"no .bvh files in folder {p}")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise ValueError(f"no such BVH file or folder: {p}")
    return out


def read_motions(paths: Any, *, progress: bool = False) -> list[Motion]:
    """Read BVH files (files or folders), centimetres to metres."""
    from tqdm.auto import tqdm

    files = bvh_files(paths)
    return [read_bvh(f) for f in tqdm(files, desc="read BVH", disable=not progress, leave=False)]


def training_frames(motions: Sequence[Motion], num_frames: int | None = 2000, every: int | None = None,
                    run: int | None = None) -> list[Motion]:
    """Frames spread evenly over motions: ``num_frames`` in total (evenly spaced over the concatenation of
    all clips), or every ``every``-th frame of each clip. Returns the sub-sampled motions.

    ``run`` (for a dynamics prior): ``num_frames`` frames as runs of ``run`` consecutive frames, ``every``
    source frames apart inside a run (default 1), the runs spread evenly over the clips; each run is its
    own motion (its own training sequence). :func:`training_frame_times` gives the frames' time stamps."""
    return [m for m, _ in _training_selection(motions, num_frames, every, run)]


def training_frame_times(motions: Sequence[Motion], num_frames: int | None = 2000, every: int | None = None,
                         run: int | None = None) -> list[np.ndarray]:
    """Time stamps (s, from the start of the source clip) of the frames :func:`training_frames` picks."""
    return [t for _, t in _training_selection(motions, num_frames, every, run)]


def _training_selection(motions: Sequence[Motion], num_frames: int | None, every: int | None, run: int | None
                        ) -> list[tuple[Motion, np.ndarray]]:
    if not motions:
        raise ValueError("no motions to take training frames from")
    if every is not None and every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if run is not None:
        return _training_runs(motions, num_frames, every or 1, run)
    if every is not None:
        return [(m.subsample(every), np.arange(0, m.num_frames, every) / m.fps) for m in motions]
    lengths = np.array([m.num_frames for m in motions])
    total = int(lengths.sum())
    if num_frames is None or num_frames >= total:
        return [(m, np.arange(m.num_frames) / m.fps) for m in motions]
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    pick = np.unique(np.round(np.linspace(0, total - 1, num_frames)).astype(np.int64))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    out = []
    for m, s, n in zip(motions, starts, lengths, strict=True):
        idx = pick[(pick >= s) & (pick < s + n)] - s
        if idx.size:
            out.append((_take(m, idx), idx / m.fps))
    return out


def _training_runs(motions: Sequence[Motion], num_frames: int | None, step: int, run: int
                   ) -> list[tuple[Motion, np.ndarray]]:
    if run < 2:
        raise ValueError(f"run must be >= 2 frames, got {run}")
    span = (run - 1) * step + 1
    # possible run starts: every source frame whose run fits inside its clip
    cands = [(i, k) for i, m in enumerate(motions) for k in range(max(0, m.num_frames - span + 1))]
    if not cands:
        raise ValueError(f"no clip has {span} frames for a run of {run} frames {step} apart")
    n_runs = len(cands) if num_frames is None else max(1, min(len(cands), num_frames // run))
    chosen = [cands[j] for j in np.unique(np.round(np.linspace(0, len(cands) - 1, n_runs)).astype(np.int64))]
    out = []
    last: dict[int, int] = {}
    for i, k in chosen:
        if k < last.get(i, -1):  # runs of one clip never overlap
            continue
        idx = k + step * np.arange(run)
        last[i] = int(idx[-1]) + 1
        out.append((_take(motions[i], idx), idx / motions[i].fps))
    return out


def procedural_motions(num_clips: int = 9, *, duration: float = 2.0, fps: float = 30.0, seed: int = 0,
                       skeleton: Skeleton | None = None, progress: bool = False) -> list[Motion]:
    """The built-in data: procedural walk, trot and canter clips (``skeleton.gaits``) of the MANN dog.

    Clip ``i`` is gait ``i % 3`` at a speed between 0.7 and 1.4 times the gait's, turning at a rate in
    [-0.6, 0.6] rad/s, with the generator's seeded variation (seed ``seed + i``).
    """
    from tqdm.auto import tqdm

    from skeleton import gaits

    sk = skeleton if skeleton is not None else dogs.mann_skeleton()
    rng = np.random.default_rng(seed)
    names = list(gaits.GAITS)
    out = []
    for i in tqdm(range(num_clips), desc="procedural gaits", disable=not progress, leave=False):
        g = names[i % len(names)]
        speed = gaits.GAITS[g].speed * float(rng.uniform(0.7, 1.4))
        out.append(gaits.generate(sk, g, duration=duration, fps=fps, speed=speed,
                                  turn_rate=float(rng.uniform(-0.6, 0.6)), heading=float(rng.uniform(-np.pi, np.pi)),
                                  seed=seed + i, name=f"{g}_{i:02d}"))
    return out


def _take(m: Motion, idx: np.ndarray) -> Motion:
    jt = None if m.joint_translations is None else m.joint_translations[idx]
    return Motion(m.skeleton, m.rotations[idx], m.root_translation[idx], jt, fps=m.fps, name=m.name)


# ---------------------------------------------------------------------------------------------- bundle
def _skeleton_to_dict(sk: Skeleton) -> dict[str, Any]:
    return {
        "names": list(sk.names),
        "parents": sk.parents.tolist(),
        "offsets": sk.offsets.tolist(),
        "channels": [list(c) for c in sk.channels or ()],
        "end_site_parents": sk.end_site_parents.tolist(),
        "end_site_offsets": sk.end_site_offsets.tolist(),
    }


def _skeleton_from_dict(d: Mapping[str, Any]) -> Skeleton:
    return Skeleton(
        tuple(d["names"]), np.asarray(d["parents"], dtype=np.int64), np.asarray(d["offsets"], dtype=np.float64),
        tuple(tuple(c) for c in d["channels"]), np.asarray(d["end_site_parents"], dtype=np.int64).reshape(-1),
        np.asarray(d["end_site_offsets"], dtype=np.float64).reshape(-1, 3),
    )


def layout_to_dict(layout: FeatureLayout) -> dict[str, Any]:
    """JSON-able description of a feature layout (skeleton, parts, representation, reference, modelled)."""
    return {
        "skeleton": _skeleton_to_dict(layout.skeleton),
        "parts": {k: list(v) for k, v in layout.parts.items()},
        "representation": layout.representation,
        "reference_rotations": np.asarray(layout.reference_rotations).tolist(),
        "modelled": np.asarray(layout.modelled).tolist(),
        "ignore_joint_translations": bool(layout.ignore_joint_translations),
    }


def layout_from_dict(d: Mapping[str, Any]) -> FeatureLayout:
    sk = _skeleton_from_dict(d["skeleton"])
    return FeatureLayout(sk, {k: tuple(v) for k, v in d["parts"].items()}, d["representation"],
                         np.asarray(d["reference_rotations"], dtype=np.float64),
                         np.asarray(d["modelled"], dtype=bool), bool(d.get("ignore_joint_translations", False)))


def _read_bundle_header(path: Path, text: str, tensors: Mapping[str, torch.Tensor]) -> tuple[dict[str, Any], FeatureLayout]:
    """The bundle config of a model file, checked (JSON, keys, checksum, layout), and its layout."""
    try:
        cfg = json.loads(text)
    except RecursionError:
        raise ModelBundleError(f"{path}: corrupt skeleton/layout header (nested too deeply)") from None
    except ValueError as e:
        raise ModelBundleError(f"{path}: corrupt skeleton/layout header ({e})") from None
    if not isinstance(cfg, dict) or cfg.get("version") != _BUNDLE_VERSION or not isinstance(cfg.get("info", {}), dict):
        raise ModelBundleError(f"{path}: corrupt skeleton/layout header (not a version {_BUNDLE_VERSION} bundle)")
    unknown = sorted(set(cfg) - {"version", "layout", "info", "kind", "checksum"})
    if unknown or cfg.get("kind") not in ("hgplvm", "flat", "pca", "poses"):
        raise ModelBundleError(f"{path}: corrupt skeleton/layout header (keys {unknown[:5]}, kind "
                               f"{cfg.get('kind')!r:.40})")
    checksum = cfg.get("checksum")
    if checksum is None:
        warnings.warn(f"{path}: the model bundle has no checksum (saved by an older version); load and save it "
                      "again to add one", ModelFileWarning, stacklevel=3)
    elif checksum != digest(cfg, tensors):
        raise ModelBundleError(f"{path}: checksum mismatch: the file is corrupt (its data or layout changed after "
                               "it was saved)")
    try:
        layout = layout_from_dict(cfg["layout"])
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError, RecursionError) as e:
        raise ModelBundleError(f"{path}: corrupt skeleton/layout header ({type(e).__name__}: {str(e)[:200]})") from None
    return cfg, layout


@dataclass(eq=False)
class DogModel:
    """A trained motion prior with the feature layout of its skeleton.

    Attributes
    ----------
    prior
        An :class:`hgplvm.HGPLVM` (any tree; flat is one node) or :class:`estimators.baselines.PCAPrior`.
    layout
        The feature layout whose columns the prior models.
    info
        Free JSON-able information (training data, iterations, training time in seconds, ...).
    model_error
        The prior's error on clips it never saw (:class:`estimators.sampling.ModelErrorCovariance` over
        the skeleton's joints and end sites, as ``hgplvm train`` makes it), or None. ``hgplvm sample``
        uses it by default.
    """

    prior: Any
    layout: FeatureLayout
    info: dict[str, Any] = field(default_factory=dict)
    model_error: Any = None

    def __post_init__(self) -> None:
        D = self.prior.num_columns
        if D != self.layout.num_columns:
            raise ModelBundleError(f"the prior models {D} columns but the layout has {self.layout.num_columns}")
        if self.model_error is not None:
            P = self.skeleton.num_joints + len(self.skeleton.end_site_names)
            if getattr(self.model_error, "num_points", None) != P:
                raise ModelBundleError(f"the model error covers {getattr(self.model_error, 'num_points', None)} "
                                       f"points; the skeleton has {P} (joints and end sites)")

    @property
    def skeleton(self) -> Skeleton:
        return self.layout.skeleton

    @property
    def kind(self) -> str:
        """``"hgplvm"`` (a tree of several nodes), ``"flat"`` (one GP node), ``"pca"`` or ``"poses"``."""
        if isinstance(self.prior, HGPLVM):
            return "hgplvm" if len(self.prior.nodes) > 1 else "flat"
        return "pca" if isinstance(self.prior, PCAPrior) else "poses"

    def with_prior(self, prior: Any, info: dict[str, Any]) -> DogModel:
        """A model with another prior over this model's feature layout (the baselines build these)."""
        return DogModel(prior, self.layout, info)

    def training_features(self) -> torch.Tensor:
        """``(N, D)`` the training features in the layout's units (float64)."""
        p = self.prior
        return (p.Yn * p.Y_scale + p.Y_mean).detach()

    def save(self, path: str | os.PathLike[str]) -> None:
        """One safetensors file: the prior's own file plus the layout under the header key "estimators"."""
        from safetensors.torch import save_file

        if isinstance(self.prior, HGPLVM):
            tensors, meta = to_safetensors(self.prior, path)
        else:
            tensors, meta = self.prior.to_safetensors()
        bundle = json.loads(json.dumps({
            "version": _BUNDLE_VERSION, "layout": layout_to_dict(self.layout), "info": self.info,
            "kind": self.kind,
        }))
        bundle["checksum"] = digest(bundle, tensors)  # the layout and every tensor (PCA priors too)
        meta[_BUNDLE_KEY] = json.dumps(bundle)
        if self.model_error is not None:  # its own header key, checksummed per array
            meta[_MODEL_ERROR_KEY] = self.model_error.to_header()
        with atomic_write(path) as tmp:  # written once
            save_file(tensors, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DogModel:
        """Read a file written by :meth:`save`.

        Raises :class:`ModelBundleError` for a file without a layout, a layout header that is not what
        :meth:`save` writes, or a checksum mismatch (bundles saved before the checksum existed load with a
        :class:`hgplvm.ModelFileWarning`); the prior's own file checks raise :class:`hgplvm.ModelFileError`.
        """
        from safetensors import safe_open

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no model file at {path}")
        try:
            with safe_open(str(path), framework="pt", device="cpu") as f:
                meta = dict(f.metadata() or {})
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as e:  # noqa: BLE001 - any reader failure is a bad file
            raise ModelBundleError(f"{path}: not a readable safetensors model file ({str(e)[:200]})") from None
        if _BUNDLE_KEY not in meta:
            raise ModelBundleError(
                f"{path}: the model file has no skeleton/feature layout (it was not written by "
                "estimators.DogModel.save, e.g. `hgplvm train`)"
            )
        cfg, layout = _read_bundle_header(path, meta[_BUNDLE_KEY], tensors)
        try:
            if cfg["kind"] == "pca":
                prior: Any = PCAPrior.load(path)
            else:
                prior = HGPLVM.load(path)
        except (KeyError, TypeError, RuntimeError, IndexError) as e:  # ValueErrors pass: ModelFileError et al.
            raise ModelBundleError(f"{path}: the prior in the file cannot be read ({str(e)[:200]})") from None
        me = None
        if _MODEL_ERROR_KEY in meta:  # optional: files without it (older ones) load with model_error None
            from .sampling.model_error import ModelErrorCovariance

            sk = layout.skeleton
            try:
                me = ModelErrorCovariance.from_header(meta[_MODEL_ERROR_KEY], sk.num_joints + len(sk.end_site_names))
            except ValueError as e:
                raise ModelBundleError(f"{path}: {e}") from None
        return cls(prior, layout, dict(cfg.get("info", {})), me)


def _tree_spec(tree: str | Mapping[str, Any] | TreeSpec, layout: FeatureLayout,
               latent_dims: int | Mapping[str, int]) -> TreeSpec:
    """The tree of :func:`train_dog_model`'s ``tree`` argument over ``layout``'s columns."""
    if isinstance(tree, TreeSpec):
        return tree
    if tree == "dog":
        return dog_tree_spec(layout, latent_dims)
    if tree == "flat":
        if not isinstance(latent_dims, int):
            raise ValueError("a flat tree needs one integer latent_dims")
        return flat_spec(layout, latent_dims)
    if isinstance(tree, Mapping):
        return TreeSpec.from_dict(tree)
    raise ValueError(f"tree must be 'dog', 'flat', a spec mapping or a TreeSpec, got {tree!r}")


@dataclass(frozen=True)
class TrainOptions:
    """What :func:`train_dog_model` trains and how (all but the motions and the run's hooks).

    Attributes
    ----------
    tree
        ``"dog"`` (the 9-node tree), ``"flat"`` (one node with ``latent_dims`` dimensions; an int), a spec
        mapping (JSON) or a :class:`hgplvm.TreeSpec` over the layout's columns.
    latent_dims
        Latent dimension(s), see :func:`dog_tree_spec`.
    num_frames, every, run
        Frame selection, see :func:`training_frames`. With the model option ``dynamics`` the frames'
        time stamps (s) go to the model, so that subsampled frames keep their time step.
    max_iter
        L-BFGS iterations.
    representation
        Rotation representation of the features.
    parts
        Part partition (default: the skeleton's built-in dog parts).
    model_options
        Options of :class:`hgplvm.HGPLVM`.
    seed
        Seed of the initialisation.
    checkpoint, checkpoint_every
        Save the model so far to ``checkpoint`` every ``checkpoint_every`` iterations (long trainings).
    keep_on_interrupt
        On ``KeyboardInterrupt`` return the model at its best state so far (``info["status"]`` is
        ``"interrupted"``) instead of raising.
    """

    tree: str | Mapping[str, Any] | TreeSpec = "dog"
    latent_dims: int | Mapping[str, int] = 3
    num_frames: int | None = 2000
    every: int | None = None
    run: int | None = None
    max_iter: int = 300
    representation: str = "sixd"
    parts: Mapping[str, Sequence[str]] | None = None
    model_options: Mapping[str, Any] | None = None
    seed: int = 0
    checkpoint: str | os.PathLike[str] | None = None
    checkpoint_every: int = 25
    keep_on_interrupt: bool = False


def train_dog_model(
    motions: Sequence[Motion],
    options: TrainOptions | None = None,
    *,
    progress: bool = False,
    on_start: Callable[[HGPLVM], None] | None = None,
    **fields: Any,
) -> DogModel:
    """Train a motion prior on motions: features -> H-GPLVM (dog tree, flat, or a given spec) -> L-BFGS.

    Parameters
    ----------
    motions
        Training motions (one skeleton).
    options
        What to train and how (:class:`TrainOptions`: the tree, the frames, iterations, checkpoints).
    progress
        Show progress bars.
    on_start
        Called with the built, untrained model just before training (e.g. to time one objective).
    **fields
        :class:`TrainOptions` fields as keywords (``tree="flat"``, ``num_frames=500``, ``max_iter=50``,
        ...), replacing those of ``options``.
    """
    bad = sorted(set(fields) - set(TrainOptions.__dataclass_fields__))
    if bad:
        raise TypeError(f"train_dog_model() got unexpected keyword arguments {bad}")
    o = replace(options or TrainOptions(), **fields)
    tree, latent_dims, max_iter, seed = o.tree, o.latent_dims, o.max_iter, o.seed
    checkpoint, checkpoint_every = o.checkpoint, o.checkpoint_every
    if not motions:
        raise ValueError("no training motions")
    sk = motions[0].skeleton
    for m in motions:
        if not m.skeleton.same_topology(sk):
            raise ValueError(f"motion {m.name!r} has another skeleton than {motions[0].name!r}")
    parts = dict(o.parts) if o.parts is not None else parts_for_skeleton(sk)
    selection = _training_selection(motions, o.num_frames, o.every, o.run)
    frames = [m for m, _ in selection]
    layout = FeatureLayout.for_skeleton(sk, parts, representation=o.representation, ignore_joint_translations=True)
    Ys, seqs = [], []
    for i, m in enumerate(frames):
        Y, _ = layout.to_features(m)
        Ys.append(Y)
        seqs.append(np.full(Y.shape[0], i))
    Y = np.concatenate(Ys)
    spec = _tree_spec(tree, layout, latent_dims)
    opts = dict(o.model_options or {})
    if opts.get("dynamics") or (isinstance(spec, TreeSpec) and spec.root_prior == "gp_time"):
        opts.setdefault("times", np.concatenate([t for _, t in selection]))
    times = opts.pop("times", None)
    model = HGPLVM(spec, Y, times=times, sequences=np.concatenate(seqs), seed=seed, **opts)
    t0 = time.perf_counter()
    info: dict[str, Any] = {}
    last = None

    def fill(last: Any, elapsed: float) -> None:
        info.update({
            "num_frames": int(Y.shape[0]),
            "clips": sorted({m.name for m in frames}),
            "max_iter": int(max_iter),
            "iterations": int(last.step) if last else 0,
            "status": last.status if last else "none",
            "objective": float(last.objective) if last else None,
            "train_seconds": elapsed,
            "torch_threads": torch.get_num_threads(),
        })

    if on_start is not None:
        on_start(model)
    states = model.iter_fit(max_iter=max_iter, progress=progress)
    try:
        for state in states:
            last = state
            if checkpoint is not None and state.step % max(1, checkpoint_every) == 0:
                fill(last, time.perf_counter() - t0)
                DogModel(model, layout, dict(info)).save(checkpoint)
    except KeyboardInterrupt:
        states.close()  # restores the best state seen, wherever the interrupt landed
        if not o.keep_on_interrupt:
            raise
        fill(last, time.perf_counter() - t0)
        info["status"] = "interrupted"
        return DogModel(model, layout, info)
    fill(last, time.perf_counter() - t0)
    return DogModel(model, layout, info)
