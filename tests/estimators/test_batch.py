"""Many clips on a Dask cluster (estimators.batch): a real LocalCluster of 2 worker processes against the
serial run, resume, a poisoned input, a worker killed mid-run, the evaluation protocol per (clip, seed)."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

pytest.importorskip("distributed", reason="the Dask tests need the extra hgplvm[dask]")

from estimators.batch import SUMMARY, evaluate_many, fit_many, open_client, read_joints_file
from estimators.cli import main
from estimators.dog import read_motions
from estimators.evaluate import default_methods, evaluate
from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts, simulate_network
from tests.conftest import require_data

# cheap fits: the tests are about the batch machinery, not accuracy
# adaptive_axes off: its per-axis noise estimate is one per fit_to_joints call (FitOptions), so a call over
# every clip (evaluate's batched fit) would be another problem than one call per clip
OPTS = {"starts": 1, "candidates": 4, "hypotheses": 1, "fine_iter": 4, "adaptive_axes": False}


@pytest.fixture(scope="module")
def mocap_clip():
    """One real MANN test clip (567 frames at 60 fps)."""
    return read_motions([require_data("mann-dog", "test", "D1_047_KAN01_001.bvh")])[0]


@pytest.fixture(scope="module")
def model_file(tiny_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "tiny.safetensors"
    tiny_model.save(path)
    return path


@pytest.fixture(scope="module")
def inputs(tiny_model, mocap_clip, tmp_path_factory):
    """Four clips of simulated network output (8 frames each, every 15th of 120 frames of the real clip)."""
    d = tmp_path_factory.mktemp("inputs")
    sk = tiny_model.skeleton
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    truth = mocap_clip.positions(include_end_sites=True)
    paths = []
    for k in range(4):
        sim = simulate_network(truth[k * 120:(k + 1) * 120:15], pp, "default", seed=k)
        paths.append(d / f"clip{k}.npz")
        np.savez(paths[-1], joints=sim.joints, confidence=sim.confidence)
    return paths


@pytest.fixture(scope="module")
def serial_dir(model_file, inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    s = fit_many(model_file, inputs, out, scheduler="serial", options=OPTS, progress=False)
    assert s["counts"] == {"done": 4, "failed": 0, "skipped": 0}
    return out


@pytest.fixture(scope="module")
def client():
    with open_client("local", 2) as (c, desc):
        assert desc == "LocalCluster of 2 worker processes"
        yield c


def assert_same_fits(a, b, names, atol=1e-9):
    for n in names:
        with np.load(a / f"{n}.fit.npz") as fa, np.load(b / f"{n}.fit.npz") as fb:
            assert sorted(fa.files) == sorted(fb.files)
            for k in fa.files:
                if fa[k].dtype.kind == "f":
                    np.testing.assert_allclose(fb[k], fa[k], rtol=0, atol=atol, err_msg=f"{n}: {k}")
                else:
                    np.testing.assert_array_equal(fb[k], fa[k], err_msg=f"{n}: {k}")


NAMES = [f"clip{k}" for k in range(4)]


def test_serial_run_is_the_plain_fit_with_markers_and_summary(serial_dir, inputs, tiny_model):
    joints, conf = read_joints_file(inputs[1])
    direct = fit_to_joints(tiny_model, joints, conf, **OPTS)
    with np.load(serial_dir / "clip1.fit.npz") as f:
        np.testing.assert_array_equal(f["joints"], direct.joints)
    marker = json.loads((serial_dir / "clip1.fit.done.json").read_text())
    assert marker["frames"] == 8 and marker["options"] == OPTS and len(marker["input_sha256"]) == 64
    summary = json.loads((serial_dir / SUMMARY).read_text())
    assert {d["output"] for d in summary["done"]} == {str(serial_dir / f"{n}.fit.npz") for n in NAMES}
    assert not [p for p in serial_dir.iterdir() if ".tmp" in p.name]


def test_named_points_are_put_in_the_models_order(serial_dir, inputs, model_file, tiny_model, tmp_path):
    """A file that names its points (``joint_names``, as ``hgplvm frontend predict`` writes) in another order
    is fitted as one clip's ``hgplvm fit --joints`` reads it: in the model's order (many clips used the file's)."""
    from estimators.joints_file import model_points

    joints, conf = read_joints_file(inputs[1])
    points, _ = model_points(tiny_model)
    rev = np.arange(joints.shape[1])[::-1]
    names = np.array([points[i][0] for i in rev])
    np.savez(tmp_path / "clip1.npz", joints=joints[:, rev], confidence=conf[:, rev], joint_names=names)
    back, _ = read_joints_file(tmp_path / "clip1.npz", tiny_model)
    np.testing.assert_array_equal(back, joints)
    s = fit_many(model_file, [tmp_path / "clip1.npz"], tmp_path / "out", scheduler="serial", options=OPTS,
                 progress=False)
    assert s["counts"]["done"] == 1
    assert_same_fits(serial_dir, tmp_path / "out", ["clip1"])


def test_local_cluster_equals_serial_and_a_poisoned_input_fails_alone(client, model_file, inputs, serial_dir,
                                                                      tmp_path):
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"\x00 not a zip archive " * 10)
    joints, conf = read_joints_file(inputs[0])
    t, j = np.argwhere(np.isfinite(joints).all(-1))[0]
    joints[t, j, 0] = np.nan  # a partly-NaN joint: the fit on the worker refuses it
    np.savez(tmp_path / "partly_nan.npz", joints=joints, confidence=conf)
    out = tmp_path / "out"
    s = fit_many(model_file, [*inputs[:2], bad, *inputs[2:], tmp_path / "partly_nan.npz"], out, client=client,
                 options=OPTS, progress=False)
    assert s["counts"] == {"done": 4, "failed": 2, "skipped": 0}
    err = {os.path.basename(f["input"]): f["error"] for f in s["failed"]}
    assert "corrupt.npz: not an .npz (zip) archive" in err["corrupt.npz"]
    assert "partly_nan.npz" in err["partly_nan.npz"] and "NaN" in err["partly_nan.npz"]
    assert not (out / "corrupt.fit.npz").exists() and not (out / "partly_nan.fit.done.json").exists()
    assert len({d["worker"] for d in s["done"]}) == 2  # both worker processes fitted clips
    assert_same_fits(serial_dir, out, NAMES)


def test_resume_after_an_interrupted_run(client, model_file, inputs, serial_dir, tmp_path):
    def stop_after_first(record):
        raise KeyboardInterrupt("stopped by the test")

    with pytest.raises(KeyboardInterrupt):
        fit_many(model_file, inputs, tmp_path, client=client, options=OPTS, progress=False,
                 callback=stop_after_first)
    summary = json.loads((tmp_path / SUMMARY).read_text())
    assert "KeyboardInterrupt" in summary["interrupted"] and summary["counts"]["done"] == 1
    first = os.path.basename(summary["done"][0]["input"]).removesuffix(".npz")
    assert sorted(p.name for p in tmp_path.glob("*.fit.*")) == [f"{first}.fit.done.json", f"{first}.fit.npz"]
    s = fit_many(model_file, inputs, tmp_path, client=client, options=OPTS, progress=False)
    assert s["counts"] == {"done": 3, "failed": 0, "skipped": 1}
    assert s["skipped"][0]["output"] == str(tmp_path / f"{first}.fit.npz")
    assert_same_fits(serial_dir, tmp_path, NAMES)
    # a marker that no longer matches its input is refitted; other options refit everything
    m = tmp_path / "clip2.fit.done.json"
    m.write_text(m.read_text().replace('"input_sha256": "', '"input_sha256": "0'))
    s = fit_many(model_file, inputs, tmp_path, scheduler="serial", options=OPTS, progress=False)
    assert s["counts"] == {"done": 1, "failed": 0, "skipped": 3} and s["done"][0]["input"] == str(inputs[2])


def test_evaluate_per_clip_and_seed_equals_serial_and_the_batched_protocol(client, tiny_model, mocap_clip):
    methods = default_methods(tiny_model, ["raw", "hgplvm"], fit_options=OPTS)
    clips = [mocap_clip.slice(0, 240), mocap_clip.slice(240, 480)]  # 4 test frames each
    kw = {"every": 60, "seeds": (0, 1)}
    dask_res = evaluate_many(methods, clips, client, **kw)
    serial_res = evaluate_many(methods, clips, scheduler="serial", **kw)
    batched = evaluate(methods, clips, **kw)
    assert dask_res["batch"]["units"] == 4 and len(dask_res["batch"]["workers"]) >= 1

    def numbers(r):
        out = {}
        for name, m in r["methods"].items():
            for k, v in m.items():
                if k in ("fps", "model", "spread"):
                    continue
                if isinstance(v, float):
                    out[(name, k)] = v
            for p, v in (m.get("parts") or {}).items():
                out[(name, "part", p)] = v
        return out

    a, b, c = numbers(serial_res), numbers(dask_res), numbers(batched)
    assert a.keys() == b.keys() == c.keys() and ("hgplvm", "mpjpe") in a
    for k in a:
        if a[k] is None:
            assert b[k] is None and c[k] is None
            continue
        assert abs(a[k] - b[k]) <= 1e-9, k
        # the per-seed batched fit of evaluate(): frames are independent problems, but float32 GP products
        # batched over another number of frames round differently (measured: 2e-4 mm in 145 mm)
        assert abs(a[k] - c[k]) <= 1e-3 * abs(a[k]) + 1e-9, k
    assert serial_res["protocol"] == dask_res["protocol"] == batched["protocol"]


def test_cli_fit_many_and_evaluate_with_a_scheduler(model_file, inputs, tmp_path, capsys, mocap_clip):
    from skeleton import write_bvh

    out = tmp_path / "fits"
    (tmp_path / "junk.npy").write_bytes(b"junk")
    rc = main(["fit", "--model", str(model_file), str(inputs[0]), str(tmp_path / "junk.npy"), "--out-dir", str(out),
               "--scheduler", "serial", "--no-progress", "--options", json.dumps(OPTS)])
    cap = capsys.readouterr()
    assert rc == 1 and "1 fitted, 0 skipped (done before), 1 failed" in cap.out
    assert "junk.npy: not a numpy .npy array" in cap.err
    assert (out / "clip0.fit.npz").is_file()
    assert main(["fit", "--model", str(model_file), "--joints", str(inputs[0])]) == 2
    assert "--out-dir" in capsys.readouterr().err
    assert main(["fit", "--model", str(model_file), str(inputs[0]), "--out", "x.npz", "--out-dir", str(out)]) == 2
    clips = tmp_path / "clips"
    clips.mkdir()
    write_bvh(clips / "c.bvh", mocap_clip.subsample(4))
    js = tmp_path / "e.json"
    assert main(["evaluate", "--model", str(model_file), "--clips", str(clips), "--methods", "raw,pca", "--seeds",
                 "0", "--every", "10", "--scheduler", "serial", "--json", str(js), "--no-progress"]) == 0
    res = json.loads(js.read_text())
    assert res["batch"]["units"] == 1 and res["methods"]["pca"]["mpjpe"] > 0


def test_a_worker_killed_during_the_run_loses_nothing(client, model_file, inputs, serial_dir, tmp_path):
    pids = client.run(os.getpid)
    killed: list[tuple[str, int]] = []

    def kill_a_busy_worker(record):
        if killed:
            return
        busy = [a for a, keys in client.processing().items() if keys]
        assert busy, "no worker had a task left to kill"
        killed.append((busy[0], len(client.processing()[busy[0]])))
        os.kill(pids[busy[0]], signal.SIGKILL)

    s = fit_many(model_file, inputs, tmp_path, client=client, options=OPTS, progress=False,
                 callback=kill_a_busy_worker)
    assert killed and killed[0][1] >= 1
    assert s["counts"] == {"done": 4, "failed": 0, "skipped": 0}
    assert_same_fits(serial_dir, tmp_path, NAMES)
