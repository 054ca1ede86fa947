"""Regenerate the fitted parameters shipped in ``skeleton/data/`` from the shared data (read in place).

- ``dog_shape_mann.json``, ``dog_shape_rgbd_dog.json``: the default dog shape model
  (:func:`skeleton.shape.fit_dog_shape_model` on ``dog-shapes/bone_lengths_12_dogs_m.csv``, InterPet4D,
  CC BY-NC 4.0), mapped onto the MANN and RGBD-Dog skeletons.
- ``mann_neutral_pose.json``: the MANN neutral pose of the gait generator
  (:func:`skeleton.gaits.fit_neutral_pose` on the clips :data:`skeleton.gaits.NEUTRAL_CLIPS` of
  ``mann-dog/train``, MANN, CC BY-NC 4.0).

Only fitted parameters are written, never the data. ``tests/skeleton/test_shape.py`` and
``test_gaits.py`` check that regenerating gives the shipped files.

Run: ``python bench/make_skeleton_data.py [--check]`` (``--check``: compare, write nothing).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skeleton import read_bvh  # noqa: E402
from skeleton.dogs import mann_skeleton, rgbd_dog_skeleton  # noqa: E402
from skeleton.gaits import MANN_ATTRIBUTION, NEUTRAL_CLIPS, fit_neutral_pose  # noqa: E402
from skeleton.rotations import matrix_to_quaternion  # noqa: E402
from skeleton.shape import (  # noqa: E402
    MANN_SHAPE_GROUPS,
    RGBD_DOG_SHAPE_GROUPS,
    fit_dog_shape_model,
    write_json_atomic,
)

DATA = ROOT.parent / "shared" / "data"
OUT = ROOT / "skeleton" / "data"


def shape_models(data: Path = DATA) -> dict[str, dict[str, Any]]:
    csv = data / "dog-shapes" / "bone_lengths_12_dogs_m.csv"
    out = {}
    for key, sk, groups in (("mann", mann_skeleton(), MANN_SHAPE_GROUPS),
                            ("rgbd_dog", rgbd_dog_skeleton(), RGBD_DOG_SHAPE_GROUPS)):
        out[f"dog_shape_{key}.json"] = fit_dog_shape_model(csv, sk, groups, reference_name=key).to_dict()
    return out


def neutral_pose_file(data: Path = DATA) -> dict[str, Any]:
    motions = [read_bvh(data / "mann-dog" / "train" / f"{c}.bvh") for c in NEUTRAL_CLIPS]
    pose = fit_neutral_pose(motions)
    q = matrix_to_quaternion(pose.rotations).numpy()
    names = motions[0].skeleton.names
    return {
        "format": "hgplvm.skeleton.NeutralPose",
        "version": 1,
        "description": "Neutral local rotations of the MANN skeleton (root relative to the heading): chordal "
        "mean over the upright frames of the listed MANN training clips; per joint the principal axis (in "
        "its own frame) of its rotations away from the neutral pose and the 0.5th/99.5th percentiles of the "
        "angle about it (radians); see skeleton.gaits.",
        "attribution": MANN_ATTRIBUTION,
        "licence": "CC BY-NC 4.0",
        "clips": list(NEUTRAL_CLIPS),
        "regenerate": "python bench/make_skeleton_data.py",
        "joints": list(names),
        "quaternions_wxyz": {n: [float(v) for v in q[j]] for j, n in enumerate(names)},
        "flexion_axes": {n: [float(v) for v in pose.flexion_axes[j]] for j, n in enumerate(names)},
        "flexion_ranges_rad": {n: [float(v) for v in pose.flexion_ranges[j]] for j, n in enumerate(names)},
    }


def all_files(data: Path = DATA) -> dict[str, dict[str, Any]]:
    files = shape_models(data)
    files["mann_neutral_pose.json"] = neutral_pose_file(data)
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with the shipped files, write nothing")
    args = ap.parse_args(argv)
    bad = 0
    for name, content in all_files().items():
        path = OUT / name
        if args.check:
            same = path.exists() and json.loads(path.read_text()) == json.loads(json.dumps(content))
            print(f"{name}: {'same' if same else 'DIFFERS'}")
            bad += not same
        else:
            OUT.mkdir(exist_ok=True)
            write_json_atomic(path, content)
            print(f"wrote {path}")
    return int(bad > 0)


if __name__ == "__main__":
    sys.exit(main())
