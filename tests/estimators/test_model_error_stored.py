"""The model error made by ``hgplvm train`` (leave-clips-out folds), stored in the model file and used by
``hgplvm sample`` by default. Procedural gaits only (no data needed); a few seconds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimators.dog import DogModel, ModelBundleError, procedural_motions


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny dog model trained by the CLI with 2 model-error folds, and its file."""
    from estimators.cli import main

    path = tmp_path_factory.mktemp("me") / "dog.safetensors"
    rc = main(["train", "--out", str(path), "--gaits", "2", "--gait-seconds", "3", "--frames", "30", "--iters", "2",
               "--latent-dims", "2", "--model-error-folds", "2", "--model-error-iters", "2", "--threads", "1",
               "--no-progress"])
    assert rc == 0
    return path, DogModel.load(path)


def test_train_stores_a_positive_definite_leave_clips_out_model_error(trained, capsys) -> None:
    path, model = trained
    me = model.model_error
    assert me is not None and me.num_points == model.skeleton.num_joints + len(model.skeleton.end_site_names)
    assert me.info["fold_recipe"]["folds"] == 2 and len(me.info["pooled"]) == 2
    assert len(me.info["clips"]) == 2  # every clip scored by the fold model that left it out
    # second moments of residuals after a fitted rigid transform: positive semi-definite (singular in the
    # directions the transform absorbs and, for these procedural gaits, in rigidly moving points); with the
    # likelihood's noise added (as the pose posterior does), positive definite
    P3 = 3 * me.num_points
    for c in (me.covariance, *me.hidden):
        w = np.linalg.eigvalsh(c)
        assert w.min() > -1e-12 * w.max() and w.max() > 1e-6  # residuals of mm, not zero
        assert np.linalg.eigvalsh(c + 0.02**2 * np.eye(P3)).min() > 0.5 * 0.02**2
    assert me.hidden_points.shape == (4, me.num_points) and me.hidden_points.any(1).all()
    assert model.info["model_error"]["frames"] == me.info["frames"] >= 3 * me.num_points


def test_model_error_round_trips_through_the_model_file(trained, tmp_path) -> None:
    from estimators.sampling import ModelErrorCovariance

    _, model = trained
    me = model.model_error
    back = ModelErrorCovariance.from_header(me.to_header(), me.num_points)
    for name in ("covariance", "occluded", "hidden", "hidden_points"):
        np.testing.assert_array_equal(getattr(back, name), getattr(me, name))
    assert back.info["frames"] == me.info["frames"]
    p = tmp_path / "again.safetensors"
    model.save(p)
    again = DogModel.load(p)
    np.testing.assert_array_equal(again.model_error.hidden, me.hidden)
    assert again.model_error.hidden_points.dtype == bool


def test_sample_uses_the_stored_model_error_by_default(trained, tmp_path, capsys) -> None:
    from estimators.sample_cli import main
    from estimators.sampling import PosteriorSamples

    path, model = trained
    truth = procedural_motions(1, duration=0.5, seed=9)[0].positions(include_end_sites=True)[:2]
    jpath, out = tmp_path / "j.npz", tmp_path / "s.npz"
    np.savez(jpath, joints=truth + 0.01)
    argv = ["sample", str(path), str(jpath), "--out", str(out), "--frames", "0", "--free", "root", "--steps", "30",
            "--walkers", "16", "--no-progress"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert PosteriorSamples.load(out).info["model_error"] == "empirical"
    assert "stored in" in cap.out and "warning" not in cap.err
    assert main([*argv, "--model-error", "none"]) == 0  # explicit none still possible, with the warning
    assert PosteriorSamples.load(out).info["model_error"] == "none" and "warning" in capsys.readouterr().err


def test_old_model_files_without_model_error_still_load_and_sample_warns(trained, tmp_path, capsys) -> None:
    from estimators.sample_cli import main

    _, model = trained
    old = DogModel(model.prior, model.layout, dict(model.info))
    p = tmp_path / "old.safetensors"
    old.save(p)
    from safetensors import safe_open

    with safe_open(str(p), framework="pt") as f:
        assert "estimators.model_error" not in (f.metadata() or {})
    assert DogModel.load(p).model_error is None
    jpath = tmp_path / "j.npy"
    np.save(jpath, np.zeros((1, model.model_error.num_points, 3)))
    assert main(["sample", str(p), str(jpath), "--out", str(tmp_path / "s.npz"), "--free", "root", "--steps", "10",
                 "--walkers", "16", "--no-progress"]) == 0
    assert "stores no model error" in capsys.readouterr().err


def test_a_damaged_stored_model_error_is_refused_by_name(trained, tmp_path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    path, model = trained
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    d = json.loads(meta["estimators.model_error"])
    d["arrays"]["covariance"]["sha256"] = "0" * 64
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata={**meta, "estimators.model_error": json.dumps(d)})
    with pytest.raises(ModelBundleError, match="covariance: checksum"):
        DogModel.load(bad)
    from estimators.sampling import ModelErrorCovariance

    P = model.model_error.num_points
    with pytest.raises(ModelBundleError, match="points"):
        DogModel(model.prior, model.layout, {}, ModelErrorCovariance(np.eye(3 * (P - 1))))


def test_train_refuses_folds_it_cannot_make_before_training(tmp_path, capsys) -> None:
    from estimators.cli import main

    rc = main(["train", "--out", str(tmp_path / "m.safetensors"), "--gaits", "4", "--gait-seconds", "1",
               "--frames", "20", "--iters", "1", "--model-error-folds", "5", "--threads", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--model-error-folds" in err and "needs at least 81" in err
    assert not (tmp_path / "m.safetensors").exists()
