"""The dog tree, the model bundle, the evaluation harness and the ``hgplvm`` command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from estimators.cli import main
from estimators.dog import (
    DOG_TREE,
    DogModel,
    ModelBundleError,
    dog_tree_spec,
    layout_from_dict,
    layout_to_dict,
    training_frames,
)
from estimators.evaluate import METRICS, default_methods, evaluate, format_table, write_json
from estimators.fitting import fit_to_joints
from skeleton import dogs
from skeleton.features import DOG_LEAF_ORDER, FeatureLayout


def test_dog_tree_spec_is_figure_14(tiny_model):
    layout = tiny_model.layout
    spec = dog_tree_spec(layout, {"root": 4, "legs": 2, "tail": 1})
    assert spec.roots == ("root",)
    assert set(spec.leaves) == set(DOG_LEAF_ORDER)
    assert spec["root"].children == DOG_TREE["root"] == ("tail", "legs", "spine", "head")
    assert spec["legs"].children == ("back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg")
    for leaf in DOG_LEAF_ORDER:
        a, b = layout.part_columns[leaf]
        assert spec[leaf].columns == tuple(range(a, b))
    assert spec["root"].latent_dim == 4 and spec["tail"].latent_dim == 1 and spec["head"].latent_dim == 3
    spec.validate_columns(layout.num_columns)
    with pytest.raises(ValueError, match="unknown nodes"):
        dog_tree_spec(layout, {"trunk": 2})
    other = FeatureLayout.for_skeleton(dogs.mann_skeleton(), {"all": dogs.MANN_JOINTS}, leaf_order=None)
    with pytest.raises(ValueError, match="dog leaves"):
        dog_tree_spec(other)


def test_training_frames_are_spread_evenly(gait_clips):
    out = training_frames(gait_clips, 50)
    assert sum(m.num_frames for m in out) == 50
    counts = [m.num_frames for m in out]
    assert max(counts) - min(counts) <= 1  # equal clip lengths: equal shares
    assert [m.num_frames for m in training_frames(gait_clips, every=10)] == [3] * 6


def test_model_bundle_round_trip_and_errors(tiny_model, tmp_path):
    path = tmp_path / "dog.safetensors"
    tiny_model.save(path)
    back = DogModel.load(path)
    assert back.kind == "hgplvm" and back.skeleton == tiny_model.skeleton
    assert back.layout.part_columns == tiny_model.layout.part_columns
    assert np.allclose(back.layout.reference_rotations, tiny_model.layout.reference_rotations)
    for k, v in tiny_model.prior.state_dict().items():
        assert torch.equal(back.prior.state_dict()[k], v)
    # the file is an ordinary hgplvm model file as well
    from hgplvm import HGPLVM

    plain = HGPLVM.load(path)
    plain_path = tmp_path / "plain.safetensors"
    plain.save(plain_path)
    with pytest.raises(ModelBundleError, match="no skeleton/feature layout"):
        DogModel.load(plain_path)
    (tmp_path / "junk.safetensors").write_bytes(b"not a model")
    with pytest.raises(ModelBundleError):
        DogModel.load(tmp_path / "junk.safetensors")
    with pytest.raises(FileNotFoundError):
        DogModel.load(tmp_path / "missing.safetensors")
    d = layout_to_dict(tiny_model.layout)
    json.dumps(d)
    assert layout_from_dict(d).num_columns == tiny_model.layout.num_columns
    # a PCA prior bundle round-trips too
    from estimators.baselines import pca_model

    pca = pca_model(tiny_model, 5)
    pca.save(tmp_path / "pca.safetensors")
    assert DogModel.load(tmp_path / "pca.safetensors").kind == "pca"


def test_evaluation_harness(tiny_model, gait_clips, tmp_path):
    methods = default_methods(tiny_model, ["raw", "hgplvm", "hgplvm_root", "flat", "pca", "nn"],
                              baseline_iter=5, pca_dim=4, fit_options={"fine_iter": 5},
                              baseline_dir=tmp_path)
    assert (tmp_path / "flat_q2_n80.safetensors").is_file()  # cached for the next run
    res = evaluate(methods, [m.subsample(3) for m in gait_clips[4:]], every=2, seeds=(0, 1))
    for name in ("raw", "hgplvm", "hgplvm_root", "flat", "pca", "nn"):
        m = res["methods"][name]
        assert set(METRICS) <= set(m)
        assert len(m["spread"]["mpjpe_visible"]["per_seed"]) == 2
    raw, fit = res["methods"]["raw"], res["methods"]["hgplvm"]
    assert raw["mpjpe"] is None and raw["mpjpe_occluded"] is None and raw["fps"] is None
    assert fit["mpjpe_visible"] < raw["mpjpe_visible"]
    assert fit["fps"] > 0 and 0 <= fit["pck50"] <= 1 and fit["bone_error"] < 1e-3
    assert set(fit["parts"]) == set(DOG_LEAF_ORDER)
    assert res["protocol"]["points_per_frame"] == 27 and res["protocol"]["seeds"] == [0, 1]
    table = format_table(res)
    assert "hgplvm" in table and "visible" in table
    write_json(res, tmp_path / "r.json")
    assert json.loads((tmp_path / "r.json").read_text())["methods"]["nn"]["mpjpe"] > 0
    with pytest.raises(ValueError, match="unknown method"):
        default_methods(tiny_model, ["magic"])


def test_cli_train_fit_evaluate_demo(tmp_path, gait_clips, capsys):
    from skeleton import write_bvh

    data = tmp_path / "clips"
    data.mkdir()
    for m in gait_clips[:4]:
        write_bvh(data / f"{m.name}.bvh", m)
    test = tmp_path / "test"
    test.mkdir()
    write_bvh(test / "held_out.bvh", gait_clips[5])
    model = tmp_path / "m.safetensors"
    assert main(["train", str(data), "--out", str(model), "--frames", "60", "--iters", "5", "--latent-dims",
                 "2", "--threads", "1", "--no-progress", "--no-encoder"]) == 0
    dm = DogModel.load(model)
    assert dm.kind == "hgplvm" and dm.prior.num_frames == 60
    assert main(["train", "--tree", "flat", "--latent-dims", "3", "--gaits", "3", "--gait-seconds", "1",
                 "--frames", "40", "--iters", "3", "--out", str(tmp_path / "flat.safetensors"),
                 "--no-progress"]) == 0
    assert DogModel.load(tmp_path / "flat.safetensors").kind == "flat"
    # fit: npz in, npz + BVH out
    X = gait_clips[5].subsample(4).positions(include_end_sites=True)
    np.savez(tmp_path / "joints.npz", joints=X, confidence=np.ones(X.shape[:2]))
    assert main(["fit", "--model", str(model), "--joints", str(tmp_path / "joints.npz"), "--out",
                 str(tmp_path / "fit.npz"), "--bvh", str(tmp_path / "fit.bvh"), "--no-progress",
                 "--options", '{"fine_iter": 5}']) == 0
    with np.load(tmp_path / "fit.npz") as f:
        assert f["joints"].shape == X.shape and np.isfinite(f["joints"]).all()
    assert (tmp_path / "fit.bvh").is_file()
    # bad input: a clear message and exit status 2, no traceback
    np.save(tmp_path / "bad.npy", X[:, :10])
    assert main(["fit", "--model", str(model), "--joints", str(tmp_path / "bad.npy"), "--out",
                 str(tmp_path / "bad.npz"), "--no-progress"]) == 2
    assert "points per frame" in capsys.readouterr().err
    assert not (tmp_path / "bad.npz").exists()
    # evaluate
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--model", str(model), "--clips", str(test), "--every", "6", "--seeds", "0",
                 "--methods", "raw,hgplvm,nn", "--json", str(out), "--no-progress",
                 "--fit-options", '{"fine_iter": 5}']) == 0
    res = json.loads(out.read_text())
    assert {"raw", "hgplvm", "nn"} == set(res["methods"])
    assert res["methods"]["hgplvm"]["mpjpe_visible"] > 0 and res["methods"]["hgplvm"]["fps"] > 0
    printed = capsys.readouterr().out
    assert "hgplvm" in printed and "visible" in printed
    # demo with its work cut down
    demo = tmp_path / "demo"
    assert main(["demo", "--out", str(demo), "--gaits", "3", "--gait-seconds", "1", "--frames", "40",
                 "--iters", "4", "--seeds", "0", "--methods", "raw,hgplvm,nn", "--latent-dims", "2"]) == 0
    for name in ("latent_space.png", "poses.png", "fitted.bvh", "results.json", "dog_model.safetensors"):
        assert (demo / name).is_file(), name
    assert "hgplvm" in capsys.readouterr().out


def test_fit_on_real_mann_frames_beats_raw_input():
    """A small model of real MANN training frames (150 frames of 6 clips); a held-out test clip."""
    from estimators.dog import read_motions, train_dog_model
    from estimators.simulate import point_parts, simulate_network
    from skeleton import read_bvh
    from tests.conftest import require_data

    train = require_data("mann-dog", "train")
    test = require_data("mann-dog", "test")
    clips = read_motions(sorted(train.glob("*.bvh"))[:: 6])
    model = train_dog_model(clips, num_frames=150, max_iter=30, latent_dims=2,
                            model_options={"lengthscale_floor": 0.3})
    motion = read_bvh(test / "D1_001_KAN01_001.bvh").subsample(40)
    truth = motion.positions(include_end_sites=True)
    sk = model.skeleton
    sim = simulate_network(truth, point_parts(model.layout.parts, sk.names, sk.end_site_parents), "default", seed=0)
    fit = fit_to_joints(model, sim.joints, sim.confidence)
    vis = ~sim.occluded
    e_fit = np.linalg.norm(fit.joints - sim.truth, axis=-1)[vis].mean()
    e_raw = np.linalg.norm(np.nan_to_num(sim.joints) - sim.truth, axis=-1)[vis].mean()
    assert e_fit < e_raw, (e_fit, e_raw)


def test_write_json_keeps_results_with_values_json_has_no_type_for(tmp_path):
    """numpy/torch values become numbers and lists; an option object (e.g. a prior) its repr, not a crash."""
    from dataclasses import dataclass
    from pathlib import Path

    import numpy as np
    import torch

    @dataclass
    class Opt:
        k: int = 3

    class Prior:
        def __repr__(self):
            return "Prior(weight=10)"

    res = {"a": np.float32(1.5), "b": np.arange(3), "c": torch.tensor([1.0, 2.0]), "d": Path("x/y.json"),
           "e": Opt(), "f": Prior(), "g": np.int64(7)}
    write_json(res, tmp_path / "r.json")
    back = json.loads((tmp_path / "r.json").read_text())
    assert back == {"a": 1.5, "b": [0, 1, 2], "c": [1.0, 2.0], "d": "x/y.json", "e": {"k": 3},
                    "f": "Prior(weight=10)", "g": 7}
