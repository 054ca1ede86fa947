"""Shared pieces of the examples: command line, output folder, dog data and the dog tree.

Not an example itself. Each example imports it as ``_common`` (the examples folder is on ``sys.path``
when a script in it runs).

Dog data: the MANN clips in ``../shared/data/mann-dog/train`` (BVH, centimetres -> metres) when they
exist, else procedural gaits from :mod:`skeleton.gaits` (the embedded default). With ``CI`` set in the
environment, or ``--quick``, everything is cut down (about 150 frames and 30 optimiser steps).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hgplvm import HGPLVM, TreeSpec
from skeleton import Motion, Skeleton, dogs, forward_kinematics, gaits, read_bvh
from skeleton.features import DOG_LEAF_ORDER, FeatureLayout

__all__ = [
    "ROOT",
    "shared_data",
    "parse_args",
    "DogData",
    "load_dog_data",
    "dog_spec",
    "train_dog",
    "get_dog_model",
    "pose_fn",
    "save_figure",
]

ROOT = Path(__file__).resolve().parents[1]

#: Locomotion clips of the MANN training set (the ones whose upright frames give the gait generator's
#: neutral pose): walk, trot and canter of one dog.
DOG_CLIPS = ("D1_007_KAN01_001", "D1_009_KAN01_001", "D1_ex04_KAN02_003")


def shared_data() -> Path:
    """``../shared/data`` next to the repository (``HGPLVM_SHARED_DATA`` overrides)."""
    env = os.environ.get("HGPLVM_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def parse_args(description: str, default_out: str = "docs/figures", extra=None) -> argparse.Namespace:
    """``--out DIR`` (figures), ``--quick`` (also on when ``CI`` is set), ``--seed``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--out", default=str(ROOT / default_out), help="folder for the figures (created)")
    p.add_argument("--quick", action="store_true", help="cut data and iterations (default when CI is set)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dpi", type=int, default=80, help="resolution of the PNGs")
    if extra is not None:
        extra(p)
    args = p.parse_args()
    args.quick = args.quick or bool(os.environ.get("CI"))
    args.out = Path(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # much faster than 2 threads on a loaded machine (see the notes)
    import matplotlib

    matplotlib.use("Agg")
    return args


@dataclass
class DogData:
    """Training frames of a dog: features ``Y (N, D)``, their layout and where each frame came from."""

    Y: np.ndarray
    layout: FeatureLayout
    skeleton: Skeleton
    clip: np.ndarray  # (N,) clip name of each frame
    sequence: np.ndarray  # (N,) int clip index
    motions: list[Motion]  # the (sub-sampled) motions the frames came from
    source: str  # "MANN" or "procedural"


def load_dog_data(frames: int = 600, fps: float = 15.0, seed: int = 0) -> DogData:
    """About ``frames`` training frames at ``fps`` from the MANN locomotion clips (or procedural gaits)."""
    train = shared_data() / "mann-dog" / "train"
    motions: list[Motion] = []
    if all((train / f"{c}.bvh").is_file() for c in DOG_CLIPS):
        per = frames // len(DOG_CLIPS)
        for c in DOG_CLIPS:
            m = read_bvh(train / f"{c}.bvh")
            step = max(1, int(round(m.fps / fps)))
            motions.append(m.slice(0, per * step, step))
        source = "MANN"
    else:
        sk = dogs.mann_skeleton()
        per = frames // 3
        for i, g in enumerate(("walk", "trot", "canter")):
            motions.append(gaits.generate(sk, g, duration=per / fps, fps=fps, seed=seed + i, name=g))
        source = "procedural"
    sk = motions[0].skeleton
    layout = FeatureLayout.for_skeleton(sk, dogs.MANN_PARTS)
    Ys, clip, seq = [], [], []
    for i, m in enumerate(motions):
        Y, _ = layout.to_features(m)
        Ys.append(Y)
        clip += [m.name] * len(Y)
        seq += [i] * len(Y)
    return DogData(np.concatenate(Ys), layout, sk, np.array(clip), np.array(seq), motions, source)


def dog_spec(layout: FeatureLayout, leaf_dim: int = 2, legs_dim: int = 3, root_dim: int = 3) -> TreeSpec:
    """RGBD-Dog's Figure 14 tree over the layout's part columns: seven leaves, ``legs`` over the four
    legs, ``root`` over tail, legs, spine and head."""
    nodes: list[dict] = [
        {"name": p, "columns": [list(layout.part_columns[p])], "latent_dim": leaf_dim} for p in DOG_LEAF_ORDER
    ]
    nodes.append({"name": "legs", "latent_dim": legs_dim,
                  "children": list(dogs.LEGS)})
    nodes.append({"name": "root", "latent_dim": root_dim, "children": ["tail", "legs", "spine", "head"]})
    return TreeSpec.from_dict({"nodes": nodes})


def train_dog(data: DogData, max_iter: int, seed: int = 0, progress: bool = True):
    """Train the dog tree on ``data``; returns ``(model, states, seconds)``."""
    model = HGPLVM(dog_spec(data.layout), data.Y, sequences=data.sequence, seed=seed)
    t0 = time.perf_counter()
    states = model.fit(max_iter=max_iter, progress=progress)
    return model, states, time.perf_counter() - t0


def get_dog_model(path: Path, data: DogData, max_iter: int, seed: int = 0) -> HGPLVM:
    """The model ``train_dog.py`` saved at ``path`` when it was trained on exactly ``data``'s frames,
    else a new one trained here for ``max_iter`` steps."""
    path = Path(path)
    if path.is_file():
        model = HGPLVM.load(path)
        if model.num_frames == data.Y.shape[0] and np.allclose(model.Y_mean.numpy(), data.Y.mean(0)):
            print(f"loaded {path}")
            return model
        print(f"{path} was trained on other frames; training a new model")
    model, states, secs = train_dog(data, max_iter=max_iter, seed=seed, progress=sys.stderr.isatty())
    print(f"trained {len(states)} steps in {secs:.1f} s ({states[-1].status})")
    return model


def pose_fn(layout: FeatureLayout):
    """``f(columns (D,)) -> joints (J, 3)`` metres, heading frame (root above the origin, facing +x)."""
    sk = layout.skeleton

    def f(cols: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            R, t = layout.from_features(torch.as_tensor(np.asarray(cols, dtype=np.float64)))
            return forward_kinematics(sk, R, t).numpy()

    return f


def save_figure(fig, path: Path, dpi: int = 80, colours: int | None = 256) -> Path:
    """Save a figure (PNG) through a temporary file and close it; prints the path.

    ``colours``: reduce the PNG to a palette of that many colours (pillow), which makes the committed
    figures several times smaller with no visible change; None keeps full colour.
    """
    import matplotlib.pyplot as plt

    from hgplvm.atomic import atomic_write

    path = Path(path)
    try:
        with atomic_write(path, suffix=path.suffix) as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
            if colours is not None and path.suffix.lower() == ".png":
                from PIL import Image

                with Image.open(tmp) as im:
                    small = im.convert("RGB").quantize(colors=colours, method=Image.Quantize.FASTOCTREE)
                small.save(tmp, optimize=True)
    finally:
        plt.close(fig)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KB)")
    return path
