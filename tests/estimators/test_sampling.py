"""Tests of estimators.sampling: a known posterior, occlusion, consistency with the fit, I/O, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from estimators.sampling import (
    LatentPosterior,
    ModelErrorCovariance,
    PosePosterior,
    PosteriorSamples,
    credible_radius,
    sample_latent_posterior,
    sample_pose_posterior,
)
from hgplvm import HGPLVM, TreeSpec
from tests.conftest import require_data


# ------------------------------------------------------------------------------------------ known posterior
def _linear_model(n: int = 80, d: int = 5, q: int = 2, noise: float = 0.3, seed: int = 0) -> HGPLVM:
    """One-node GPLVM with a linear kernel and fixed noise (probabilistic PCA); untrained (PCA init)."""
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((n, q))
    Wt = rng.standard_normal((q, d))
    Y = Z @ Wt + 0.3 * rng.standard_normal((n, d))
    spec = TreeSpec.from_dict({"nodes": [{"name": "x", "latent_dim": q, "columns": [[0, d]],
                                          "kernel": "linear", "noise": noise}]})
    return HGPLVM(spec, Y, scaling="none")


def _reference_log_density(model: HGPLVM, y: np.ndarray, obs: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """log p(x | y*) up to a constant on grid points (G, q), written out independently (numpy).

    The linear-kernel GP is Bayesian linear regression: with Lambda the kernel's ARD variances and s2 the
    noise, A = (Lambda^-1 + X^T X / s2)^-1, the predictive mean is x A X^T T / s2 and the predictive
    variance s2 + x A x^T, the same for every column. Prior N(0, I); only observed columns count.
    """
    node = model.nodes["x"]
    X = node.X.detach().numpy()
    T = model.Yn.numpy()
    lam = node.kernel.variance.detach().numpy().reshape(-1)
    s2 = float(node.noise)
    A = np.linalg.inv(np.diag(1.0 / lam) + X.T @ X / s2)
    Wm = A @ X.T @ T / s2  # (q, d)
    yn = ((y - model.Y_mean.numpy()) / model.Y_scale.numpy())[obs]
    mean = grid @ Wm[:, obs]
    var = s2 + np.einsum("gi,ij,gj->g", grid, A, grid)
    k = obs.sum()
    return (-0.5 * (grid**2).sum(-1) - 0.5 * k * np.log(var)
            - 0.5 * ((yn - mean) ** 2).sum(-1) / var)


def _gaussian_posterior(model: HGPLVM, y: np.ndarray, obs: np.ndarray, at: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The closed-form Gaussian posterior with the predictive variance held at its value at ``at``:
    precision I + W W^T / v, mean (precision)^-1 W y / v."""
    node = model.nodes["x"]
    X = node.X.detach().numpy()
    lam = node.kernel.variance.detach().numpy().reshape(-1)
    s2 = float(node.noise)
    A = np.linalg.inv(np.diag(1.0 / lam) + X.T @ X / s2)
    Wm = (A @ X.T @ model.Yn.numpy() / s2)[:, obs]
    yn = ((y - model.Y_mean.numpy()) / model.Y_scale.numpy())[obs]
    v = s2 + at @ A @ at
    prec = np.eye(len(at)) + Wm @ Wm.T / v
    C = np.linalg.inv(prec)
    return C @ Wm @ yn / v, C


def _quadrature_moments(logp: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = np.exp(logp - logp.max())
    w /= w.sum()
    m = w @ grid
    d = grid - m
    return m, (w[:, None] * d).T @ d


def test_latent_posterior_matches_the_analytic_posterior() -> None:
    """Two rows sampled together (lockstep): one fully observed, one with 2 of 5 columns observed. The
    sample mean and covariance match the exact posterior (closed-form density, moments by quadrature on a
    fine grid) within Monte Carlo error (ESS from emcee's autocorrelation time)."""
    model = _linear_model()
    rng = np.random.default_rng(1)
    Ytrue = model.decode(torch.tensor([[0.8, -0.5], [-1.0, 0.4]])).mean.detach().numpy()
    Y = Ytrue + 0.5 * rng.standard_normal(Ytrue.shape)
    mask = np.ones_like(Y, dtype=bool)
    mask[1, [0, 2, 3]] = False
    Y[~mask] = np.nan
    res = sample_latent_posterior(model, Y, mask, walkers=32, steps=1500, burn=300, seed=3)
    assert res.kind == "latent" and res.chain.shape == (2, 1500, 32, 2)
    assert np.all((res.mean_acceptance > 0.4) & (res.mean_acceptance < 0.9))
    # the stored log-probabilities are each row's own (the batched evaluation kept the rows apart)
    post = LatentPosterior(model, Y, mask)
    for t in range(2):
        th = res.chain[t, -1]
        lp = post.log_prob_numpy(th, np.full(len(th), t))
        np.testing.assert_allclose(lp, res.log_prob[t, -1], rtol=1e-10, atol=1e-10)
    # exact moments
    g = np.linspace(-5, 5, 401)
    G = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    for t in range(2):
        m_ref, C_ref = _quadrature_moments(_reference_log_density(model, Y[t], mask[t], G), G)
        sd = np.sqrt(np.diag(C_ref))
        assert sd.min() > 0.05, "the posterior must be a real distribution, not a point"
        assert np.abs(m_ref).max() > 0.3 * sd.max() or np.abs(C_ref - np.eye(2)).max() > 0.2, \
            "the data must move the posterior away from the prior"
        ess = res.effective_sample_size[t].min()
        assert ess > 500
        # the closed-form Gaussian (predictive variance at the mean) is the same posterior to 1/4 of the MC error
        m_g, C_g = _gaussian_posterior(model, Y[t], mask[t], m_ref)
        assert np.all(np.abs(m_g - m_ref) < 0.25 * sd / math.sqrt(ess))
        assert np.all(np.abs(np.sqrt(np.diag(C_g)) / sd - 1) < 0.25 / math.sqrt(2 * ess))
        m, C = res.parameter_mean[t], res.parameter_cov[t]
        assert np.all(np.abs(m - m_ref) < 4.5 * sd / math.sqrt(ess)), (t, m, m_ref, sd, ess)
        rel = np.abs(np.sqrt(np.diag(C)) / sd - 1)
        assert np.all(rel < 4.5 / math.sqrt(2 * ess) + 0.01), (t, rel, ess)
        rho, rho_ref = C[0, 1] / np.sqrt(C[0, 0] * C[1, 1]), C_ref[0, 1] / (sd[0] * sd[1])
        assert abs(rho - rho_ref) < 4.5 * (1 - rho_ref**2) / math.sqrt(ess) + 0.01, (t, rho, rho_ref)
    # a partly observed row is less certain than the full one
    assert np.linalg.det(res.parameter_cov[1]) > np.linalg.det(res.parameter_cov[0])
    # features: observed columns near the data, the posterior predictive variance positive everywhere
    assert res.feature_mean.shape == (2, 5) and np.all(res.feature_var > 0)


def test_credible_radius_is_the_chi_square_quantile() -> None:
    rng = np.random.default_rng(0)
    r2 = (rng.standard_normal((200000, 3)) ** 2).sum(-1)
    assert abs(np.mean(r2 <= credible_radius(0.9) ** 2) - 0.9) < 0.005
    with pytest.raises(ValueError, match="credible level"):
        credible_radius(1.0)


# ------------------------------------------------------------------------------------------ dog model
@pytest.fixture(scope="module")
def dog():
    """A small dog H-GPLVM trained briefly on part of one real training clip, and one test frame."""
    from estimators.dog import read_motions, train_dog_model
    from estimators.simulate import point_parts
    from skeleton import dogs

    torch.set_num_threads(1)
    train = require_data("mann-dog", "train")
    test = require_data("mann-dog", "test")
    m = read_motions([train / "D1_007_KAN01_001.bvh"])[0].slice(0, 1200, 8)
    model = train_dog_model([m], num_frames=None, max_iter=25, latent_dims=2, seed=0)
    truth = read_motions([test / "D1_001_KAN01_001.bvh"])[0].positions(include_end_sites=True)[[300]]
    sk = model.skeleton
    parts = point_parts(dogs.MANN_PARTS, sk.names, sk.end_site_parents)
    return model, truth, parts


def _observe(truth: np.ndarray, parts: np.ndarray, leg: str | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    yaw = 0.7
    R = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    X = truth @ R.T + np.array([0.3, 0.1, 2.5])
    X = X + rng.standard_normal(X.shape) * np.array([0.02, 0.02, 0.04])
    C = np.ones(X.shape[:2])
    if leg is not None:
        occ = parts == leg
        X[:, occ] = np.nan
        C[:, occ] = 0.0
    return X, C


@pytest.fixture(scope="module")
def seen_and_hidden(dog):
    """The same frame with and without the front-left leg, observations of both, sampled together."""
    model, truth, parts = dog
    Xo, Co = _observe(truth, parts, "front_left_leg", seed=0)
    Xv, Cv = _observe(truth, parts, None, seed=0)
    X, C = np.concatenate([Xv, Xo]), np.concatenate([Cv, Co])
    kw = {"free": "all", "tree_variance": "map", "walkers": 48, "steps": 300, "burn": 50, "refine_iter": 30,
          "seed": 0}
    return X, C, kw, sample_pose_posterior(model, X, C, **kw)


def test_occluded_joints_have_larger_spread(dog, seen_and_hidden) -> None:
    """Without a model-error term the occluded leg is held only by the tree prior: its far end spreads
    more when it is occluded than when it is seen (the shoulder follows the spine); the other legs'
    spread hardly changes."""
    model, truth, parts = dog
    X, C, kw, res = seen_and_hidden
    assert res.joint_mean.shape == (2, X.shape[1], 3) and res.joint_cov.shape == (2, X.shape[1], 3, 3)
    occ = np.flatnonzero(parts == "front_left_leg")  # LeftShoulder, LeftArm, LeftForeArm, LeftHand, site
    ratio = res.joint_spread[1] / res.joint_spread[0]
    msg = (res.joint_spread[:, occ] * 1000).round(1)
    assert ratio[occ].mean() > 1.05, msg
    assert ratio[occ[-3:]].mean() > 1.1, msg
    other = np.isin(parts, ["back_left_leg", "back_right_leg", "front_right_leg"])
    assert ratio[other].mean() < 1.2, ratio[other]
    # the summaries are consistent: per-axis sd within the ellipsoid radii, regions hold their samples
    _, radii, _ = res.credible_ellipsoids(0.9)
    assert np.all(res.joint_std <= radii.max(-1, keepdims=True) / credible_radius(0.9) * (1 + 1e-9))
    assert res.inside(res.joint_mean, 0.9).all()
    axes = res.inside(res.joint_samples[:, 0], 0.9, region="axes")
    assert axes.shape == (2, X.shape[1], 3) and axes.mean() > 0.5


def test_empirical_model_error(dog, seen_and_hidden, tmp_path) -> None:
    """The prior's error measured on held-out frames of another training clip (seen, and with each leg
    hidden in turn) widens every joint's posterior, the hidden leg's far end most; samples save and load;
    with h5py installed (the ``sampling`` extra) the HDF5 backend holds the same chain as the result."""
    import importlib.util

    from estimators.dog import read_motions
    from estimators.sampling import estimate_model_error

    model, truth, parts = dog
    X, C, kw, plain = seen_and_hidden
    held = read_motions([require_data("mann-dog", "train") / "D1_006_KAN01_001.bvh"])[0].slice(0, 1000, 10)
    me = estimate_model_error(model, [held])
    P = X.shape[1]
    assert me.covariance.shape == (3 * P, 3 * P) and me.occluded.shape == (P, 3, 3)
    assert me.hidden.shape == (4, 3 * P, 3 * P) and me.hidden_points.shape == (4, P)
    legs4 = np.isin(parts, ["back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg"])
    np.testing.assert_array_equal(me.hidden_points.sum(0), legs4)  # each leg point in exactly one group
    # a group's hidden block is its points' occluded second moment (the same fits)
    for g in range(4):
        for j in np.flatnonzero(me.hidden_points[g]):
            np.testing.assert_allclose(me.hidden[g, 3 * j:3 * j + 3, 3 * j:3 * j + 3], me.occluded[j])
    assert len(me.info["hidden_seen_rms_mm"]) == len(me.info["clean_seen_rms_mm"]) == 4
    assert np.all(np.linalg.eigvalsh(me.covariance) > -1e-12)
    legs = np.isin(parts, ["back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg"])
    assert np.isfinite(me.occluded[legs]).all() and np.isnan(me.occluded[~legs]).all()
    assert me.info["occluded"]["mean_error_mm"] > me.info["mean_error_mm"]  # a hidden leg is guessed worse
    h5 = tmp_path / "chain.h5" if importlib.util.find_spec("h5py") is not None else None
    wide = sample_pose_posterior(model, X, C, model_error=me, backend=h5, **kw)
    assert np.all(wide.joint_spread.mean(-1) > plain.joint_spread.mean(-1))
    occ = np.flatnonzero(parts == "front_left_leg")
    assert np.all(wide.joint_spread[1, occ[-3:]] > 1.5 * wide.joint_spread[0, occ[-3:]])
    path = tmp_path / "s.npz"
    wide.save(path)
    back = PosteriorSamples.load(path)
    np.testing.assert_array_equal(back.chain, wide.chain)
    np.testing.assert_array_equal(back.joint_cov, wide.joint_cov)
    assert back.parameter_names == wide.parameter_names and back.info["model_error"] == "empirical"
    me.save(tmp_path / "me.npz")
    back_me = ModelErrorCovariance.load(tmp_path / "me.npz")
    np.testing.assert_array_equal(back_me.occluded, me.occluded)
    np.testing.assert_array_equal(back_me.hidden, me.hidden)
    np.testing.assert_array_equal(back_me.hidden_points, me.hidden_points)
    if h5 is not None:
        import emcee

        for t in range(2):
            stored = emcee.backends.HDFBackend(str(h5), name=f"frame_{t}", read_only=True).get_chain()
            np.testing.assert_array_equal(stored, wide.chain[t])
        assert not (tmp_path / "chain.h5.partial").exists()


def test_model_error_is_measured_on_unseen_clips_only(dog) -> None:
    """The model's own training clips are refused (frames between its training frames are too easy);
    leave-clips-out pairs a fold model with exactly the clips it was not trained on."""
    from estimators.dog import read_motions
    from estimators.sampling import (
        estimate_model_error,
        leave_clips_out_folds,
        leave_clips_out_model_error,
    )

    model, truth, parts = dog
    train = require_data("mann-dog", "train")
    own, other = read_motions([train / "D1_007_KAN01_001.bvh", train / "D1_006_KAN01_001.bvh"])
    with pytest.raises(ValueError, match="trained on.*D1_007"):
        estimate_model_error(model, [own.slice(1, 1200, 8)])
    folds = leave_clips_out_folds([model], [own, other], every=25)
    assert len(folds) == 1 and [m.name for m in folds[0][1]] == ["D1_006_KAN01_001"]
    assert folds[0][1][0].num_frames == len(range(0, other.num_frames, 25))
    with pytest.raises(ValueError, match="leaves none out"):
        leave_clips_out_folds([model], [own])
    with pytest.raises(ValueError, match="never scores"):
        leave_clips_out_model_error(folds, allow_training_clips=True)


def test_model_error_pool_weights_by_frames() -> None:
    """Pooled second moments are the frame- (point-) weighted means of the folds' second moments."""
    rng = np.random.default_rng(0)
    P, G = 4, 2
    hp = np.array([[1, 1, 0, 0], [0, 0, 1, 1]], dtype=bool)

    def fold(n: int) -> ModelErrorCovariance:
        A = rng.standard_normal((3 * P, 3 * P))
        occ = np.stack([np.eye(3) * rng.uniform(1, 2) for _ in range(P)])
        hid = np.stack([A @ A.T * rng.uniform(1, 2) for _ in range(G)])
        info = {"frames": n, "clips": [f"c{n}"], "mean_error_mm": float(n),
                "occluded": {"groups": [["a"], ["b"]], "points": 2 * n, "counts": [n // 2] * P,
                             "mean_error_mm": 2.0 * n},
                "hidden_frames": [n // 2, n - n // 2]}
        return ModelErrorCovariance(A @ A.T, occ, info, hid, hp)

    a, b = fold(10), fold(30)
    pooled = ModelErrorCovariance.pool([a, b])
    np.testing.assert_allclose(pooled.covariance, (10 * a.covariance + 30 * b.covariance) / 40)
    np.testing.assert_allclose(pooled.occluded, (5 * a.occluded + 15 * b.occluded) / 20)
    np.testing.assert_allclose(pooled.hidden[1], (5 * a.hidden[1] + 15 * b.hidden[1]) / 20)
    assert pooled.info["frames"] == 40 and pooled.info["clips"] == ["c10", "c30"]
    assert pooled.info["mean_error_mm"] == pytest.approx(25.0)
    np.testing.assert_array_equal(pooled.hidden_points, hp)
    with pytest.raises(ValueError, match="no model errors"):
        ModelErrorCovariance.pool([])
    with pytest.raises(ValueError, match="hidden_points"):
        ModelErrorCovariance(a.covariance, hidden=a.hidden, hidden_points=hp[:, :2])


def test_hidden_group_covariance_is_used_for_its_occlusion_pattern(dog) -> None:
    """A frame whose unseen points are exactly one occlusion group gets that group's joint residual
    covariance (rotated into the camera); a frame that sees everything the all-seen covariance."""
    model, truth, parts = dog
    Xv, Cv = _observe(truth, parts, None, seed=6)
    Xo, Co = _observe(truth, parts, "back_left_leg", seed=6)
    X, C = np.concatenate([Xv, Xo]), np.concatenate([Cv, Co])
    P = X.shape[1]
    legs = ["back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg"]
    hp = np.stack([parts == leg for leg in legs])
    base = np.kron(np.eye(P), 1e-4 * np.eye(3))
    hid = np.stack([np.kron(np.eye(P), (2e-4 + 1e-4 * g) * np.eye(3)) for g in range(4)])
    me = ModelErrorCovariance(base, np.full((P, 3, 3), np.nan), {"frames": 100}, hid, hp)
    lat = {k: np.repeat(v.X.detach()[:1].numpy(), 2, 0) for k, v in model.prior.nodes.items()}
    yaw = 0.3
    R = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    post = PosePosterior(model, X, C, lat, np.stack([R, R]), np.zeros((2, 3)), model_error=me)
    post.linearise(post.start())
    S = post._lin["S"].numpy()
    Rb = np.kron(np.eye(P), R)
    np.testing.assert_allclose(S[0], Rb @ base @ Rb.T, atol=1e-15)
    np.testing.assert_allclose(S[1], Rb @ hid[0] @ Rb.T, atol=1e-15)


def test_pose_log_prob_matches_the_fit_objective(dog) -> None:
    """With the fit's weights and the squared loss, -log p(theta) at the fit's parameters is the fit's own
    objective plus the noise model's normalising constant: the sampler sees the fitter's problem."""
    from estimators.fitting import fit_to_joints
    from estimators.weights import fitting_weights

    model, truth, parts = dog
    X, C = _observe(truth, parts, "back_right_leg", seed=1)
    sig = (0.02, 0.02, 0.04)
    # adaptive_sigma=0: the objective with this sigma (the adaptive pass reports it with its own, smaller one)
    fit = fit_to_joints(model, X, C, free="root", loss="squared", sigma=sig, adaptive_sigma=0.0)
    W = fitting_weights(X, fit.skeleton, C)
    post = PosePosterior(model, X, W, fit.latents, fit.rotation, fit.translation, sigma=sig, free="root")
    th = post.start()
    lp = post.log_prob_numpy(th, np.zeros(1, dtype=np.int64))
    const = -(np.log(sig).sum() + 1.5 * math.log(2 * math.pi)) * W.sum()
    # the fitter computes its GP products in float32 (estimators/decoding.py), the sampler in float64
    np.testing.assert_allclose(-lp[0] + const, fit.objective[0], rtol=1e-4)


def test_hdf5_backend_without_h5py_names_the_extra(dog, monkeypatch) -> None:
    import importlib.util

    model, truth, parts = dog
    X, C = _observe(truth, parts, None, seed=3)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "h5py" else real(name, *a))
    with pytest.raises(ImportError, match=r"sampling.*extra|hgplvm\[sampling\]"):
        sample_pose_posterior(model, X, C, free="root", steps=10, refine_iter=0, backend="x.h5")


def test_bad_input(dog) -> None:
    model, truth, parts = dog
    X, C = _observe(truth, parts, "tail", seed=4)
    with pytest.raises(ValueError, match="walkers"):
        sample_pose_posterior(model, X, C, free="all", walkers=8, steps=10, refine_iter=0)
    lat = {k: v.X.detach()[:1].numpy() for k, v in model.prior.nodes.items()}
    with pytest.raises(ValueError, match="missing.*positive weight"):
        PosePosterior(model, X, np.ones(X.shape[:2]), lat, np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="sigma"):
        PosePosterior(model, X, C, lat, np.eye(3)[None], np.zeros((1, 3)), sigma=-1.0)
    with pytest.raises(ValueError, match="noise"):
        PosePosterior(model, X, C, lat, np.eye(3)[None], np.zeros((1, 3)), noise="cauchy")
    with pytest.raises(ValueError, match="Gaussian"):
        PosePosterior(model, X, C, lat, np.eye(3)[None], np.zeros((1, 3)), noise="student_t", model_error="gp")
    with pytest.raises(ValueError, match="covariance"):
        PosePosterior(model, X, C, lat, np.eye(3)[None], np.zeros((1, 3)), model_error=ModelErrorCovariance(np.eye(6)))
    with pytest.raises(ValueError, match="joints must"):
        sample_pose_posterior(model, X[0, :5], None, steps=10)
    with pytest.raises(ValueError, match="mask must be boolean"):
        LatentPosterior(model.prior, np.zeros((1, model.prior.num_columns)), np.zeros(model.prior.num_columns))


def test_student_t_and_cli(dog, tmp_path, capsys) -> None:
    """``hgplvm sample`` writes a samples file and a JSON summary (Student-t likelihood, root latent)."""
    from estimators.sample_cli import main

    model, truth, parts = dog
    X, C = _observe(truth, parts, "head", seed=5)
    mpath, jpath = tmp_path / "m.safetensors", tmp_path / "j.npz"
    model.save(mpath)
    np.savez(jpath, joints=np.concatenate([X, X]), confidence=np.concatenate([C, C]))
    out, summ = tmp_path / "s.npz", tmp_path / "s.json"
    rc = main(["sample", str(mpath), str(jpath), "--out", str(out), "--summary", str(summ), "--frames", "1",
               "--free", "root", "--noise", "student_t", "--df", "5", "--steps", "60", "--walkers", "16",
               "--no-progress"])
    assert rc == 0
    res = PosteriorSamples.load(out)
    assert res.chain.shape == (1, 60, 16, len(res.parameter_names)) and res.info["noise"] == "student_t"
    s = json.loads(summ.read_text())
    assert s["frames"][0]["frame"] == 1 and len(s["frames"][0]["joint_std_mm"]) == X.shape[1]
    assert "accept" in capsys.readouterr().out
    rc = main(["sample", str(mpath), str(jpath), "--out", str(out), "--frames", "7"])
    assert rc == 2 and "frames" in capsys.readouterr().err
    # a saved model error is read back and used
    P = X.shape[1]
    mefile = tmp_path / "me.npz"
    ModelErrorCovariance(np.kron(np.eye(P), 1e-4 * np.eye(3)), np.full((P, 3, 3), np.nan), {"frames": 0}).save(mefile)
    rc = main(["sample", str(mpath), str(jpath), "--out", str(out), "--frames", "0", "--free", "root",
               "--model-error", str(mefile), "--steps", "40", "--walkers", "16", "--no-progress"])
    assert rc == 0 and PosteriorSamples.load(out).info["model_error"] == "empirical"
    # the model error is measured on clips the model never saw: its own training clip is refused
    own = str(require_data("mann-dog", "train") / "D1_007_KAN01_001.bvh")
    rc = main(["sample", str(mpath), str(jpath), "--out", str(out), "--model-error-from", own, "--no-progress"])
    assert rc == 2 and "trained on" in capsys.readouterr().err
    rc = main(["sample", str(mpath), str(jpath), "--out", str(out), "--model-error-folds", str(mpath)])
    assert rc == 2 and "--model-error-clips" in capsys.readouterr().err
    rc = main(["sample", str(mpath), str(jpath), "--out", str(out), "--model-error-folds", str(mpath),
               "--model-error-clips", own])
    assert rc == 2 and "leaves none out" in capsys.readouterr().err


def test_sample_reads_named_points_in_the_models_order(dog, tmp_path) -> None:
    """``hgplvm sample`` reads a joints file as ``hgplvm fit --joints`` does: named points in the model's order."""
    from estimators.joints_file import model_points
    from estimators.sample_cli import read_joints

    model, truth, parts = dog
    X, C = _observe(truth, parts, "head", seed=5)
    points, _ = model_points(model)
    rev = np.arange(X.shape[1])[::-1]
    path = tmp_path / "named.npz"
    np.savez(path, joints=X[:, rev], confidence=C[:, rev], joint_names=np.array([points[i][0] for i in rev]))
    back, conf = read_joints(path, model)
    np.testing.assert_array_equal(back, X)
    np.testing.assert_array_equal(conf, C)


@pytest.mark.parametrize("extra, message", [
    (["--save-model-error", "me.npz"], "--save-model-error writes a measured model error"),
    (["--model-error-clips", "c"], "--model-error-clips are the fold models' clips"),
    (["--model-error", "none", "--model-error-from", "c"], "--model-error takes a stored model error"),
    (["--model-error-folds", "f", "--model-error-from", "c"], "two ways to measure the model error"),
    (["--df", "3"], "--df is the Student-t noise's"),
    (["--free", "root", "--tree-variance", "map"], "--tree-variance is the internal nodes'"),
])
def test_sample_options_that_would_be_ignored_are_errors(extra, message, capsys) -> None:
    from estimators.sample_cli import main

    assert main(["sample", "missing.safetensors", "j.npz", "--out", "s.npz", *extra]) == 2
    assert message in capsys.readouterr().err


def test_sample_threads_are_checked_while_parsing(capsys) -> None:
    from estimators.sample_cli import main

    with pytest.raises(SystemExit) as e:  # --threads 0 was ignored, -1 a torch error: now the parser's
        main(["sample", "missing.safetensors", "j.npz", "--out", "s.npz", "--threads", "0"])
    assert e.value.code == 2 and "--threads" in capsys.readouterr().err
