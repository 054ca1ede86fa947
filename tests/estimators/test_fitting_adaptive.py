"""FitOptions.adaptive_sigma / adaptive_axes: the noise scale (and its per-camera-axis ratio) estimated from the
first pass's residuals, a tighter second pass on clean input, a per-axis pass on anisotropic noise, a no-op
where neither applies, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.decoding import TreeDecoder
from estimators.fit_adaptive import AXES_TOLERANCE, CHI3_MEDIAN, adaptive_iterations, data_sigma
from estimators.fit_problem import Body, Fitter
from estimators.fit_state import Hypotheses
from estimators.fitting import FitOptions, fit_to_joints
from estimators.simulate import NoiseModel, point_parts, simulate_network

CLEAN_ONE_LEG = NoiseModel(sigma_xy=0.0, sigma_z=0.0, outlier_rate=0.0, occlusion_rate=1.0)


def _sim(model, truth, noise, seed=2):
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)
    return simulate_network(truth, pp, noise, seed=seed)


def _training_points(model, idx):
    """The decoder, latents and points (B, P, 3) of training frames ``idx`` (model frame = camera)."""
    sk = model.skeleton
    P = sk.num_joints + sk.num_end_sites
    dec = TreeDecoder(model.prior, "all")
    z = {k: v[idx] for k, v in model.prior.latents.items()}
    with torch.no_grad():
        pts = Body(model.layout, sk, P, torch.float64).points(dec.features(z)).numpy()
    return dec, z, pts


def _one_hypothesis(z, B):
    eye = torch.eye(3, dtype=torch.float64).expand(B, 3, 3)
    return Hypotheses(z, eye, torch.zeros(B, 3, dtype=torch.float64), torch.zeros(B, dtype=torch.float64))


def test_data_sigma_is_the_robust_residual_scale_clipped_to_sigma(tiny_model):
    """``sigma' = sigma * clip(k * s / sigma, 0.1, 1)`` with ``s`` the median residual distance / 1.538 of
    each frame's best hypothesis, over its points of positive weight only (``adaptive_axes=False``)."""
    sk = tiny_model.skeleton
    dec, z, pts = _training_points(tiny_model, torch.tensor([5, 30]))
    rng = np.random.default_rng(0)
    offs = rng.normal(size=pts.shape)
    offs /= np.linalg.norm(offs, axis=-1, keepdims=True)
    dist = rng.uniform(0.0, 0.02, size=pts.shape[:2])  # residual distances, metres
    X = pts + offs * dist[..., None]
    W = np.ones(X.shape[:2])
    W[:, :3] = 0.0  # unweighted points: not counted
    X[:, :3] += 5.0
    H = 2
    rows = torch.tensor([0, 0, 1, 1])
    worse = {k: v.repeat_interleave(H, 0).clone() for k, v in z.items()}
    for k in worse:
        worse[k][1::2] += 0.5  # the second hypothesis of each frame is elsewhere (and worse)
    state = Hypotheses(worse, torch.eye(3, dtype=torch.float64).expand(4, 3, 3), torch.zeros(4, 3, dtype=torch.float64),
                       torch.tensor([1.0, 2.0, 1.0, 2.0], dtype=torch.float64))
    s = np.median(dist[:, 3:]) / CHI3_MEDIAN  # (torch takes the lower middle of an even count)
    for k, sigma in ((1.0, 0.015), (0.5, (0.01, 0.01, 0.02)), (100.0, 0.015), (1e-6, 0.015)):
        opt = FitOptions(sigma=sigma, adaptive_sigma=k, adaptive_axes=False)
        fitter = Fitter(tiny_model, X, W, sk, opt)
        got = data_sigma(fitter, dec, state, rows, H).numpy()
        sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (3,))
        factor = min(1.0, max(0.1, k * s / sig.mean()))
        assert np.allclose(got, sig * factor, rtol=2e-2), (k, sigma, got, sig * factor)


def test_data_sigma_recovers_a_known_anisotropic_noise_per_camera_axis(tiny_model):
    """Residuals of known per-axis deviations (10, 10, 30 mm) on every point: ``adaptive_axes`` gives sigma'
    their ratio (0.6, 0.6, 1.8) at the level of the scalar estimate; the scalar estimate keeps sigma's."""
    sk = tiny_model.skeleton
    idx = torch.arange(0, 40, 2)
    dec, z, pts = _training_points(tiny_model, idx)
    dev = np.array([0.01, 0.01, 0.03])
    X = pts + np.random.default_rng(1).normal(size=pts.shape) * dev
    W = np.ones(X.shape[:2])
    state, rows = _one_hypothesis(z, len(idx)), torch.arange(len(idx))
    for k in (100.0, 0.5):  # the level untightened / tightened
        axes = data_sigma(Fitter(tiny_model, X, W, sk, FitOptions(adaptive_sigma=k, adaptive_axes=True)), dec, state, rows,
                          1).numpy()
        scalar = data_sigma(Fitter(tiny_model, X, W, sk, FitOptions(adaptive_sigma=k, adaptive_axes=False)),
                            dec, state, rows, 1).numpy()
        assert np.allclose(axes.mean(), scalar.mean(), rtol=1e-9)
        assert np.allclose(axes / axes.mean(), dev / dev.mean(), rtol=0.15), axes
        assert np.allclose(scalar, scalar[0])  # sigma 0.015 on every axis, scaled
    # isotropic residuals: the estimated ratio is within the tolerance, so no per-axis pass
    Xi = pts + np.random.default_rng(2).normal(size=pts.shape) * 0.02
    f = Fitter(tiny_model, Xi, W, sk, FitOptions(adaptive_sigma=100.0, adaptive_axes=True))
    sig = data_sigma(f, dec, state, rows, 1)
    assert float(sig.max() / sig.min()) < AXES_TOLERANCE
    assert adaptive_iterations(f.opt, f.sigma, sig) == 0


def test_adaptive_iterations_per_case():
    """A lower level: ``adaptive_iter``; the same level, another axis ratio: ``adaptive_axes_iter`` (only
    with ``adaptive_axes``); the same ratio within the tolerance, or a higher level: none."""
    opt = FitOptions(adaptive_iter=30, adaptive_axes=True, adaptive_axes_iter=7)
    s = torch.tensor([0.015, 0.015, 0.015], dtype=torch.float64)
    aniso = torch.tensor([0.012, 0.012, 0.021], dtype=torch.float64)  # mean 0.015
    assert adaptive_iterations(opt, s, 0.5 * s) == 30
    assert adaptive_iterations(opt, s, 0.5 * aniso) == 30
    assert adaptive_iterations(opt, s, aniso) == 7
    assert adaptive_iterations(FitOptions(adaptive_axes=False), s, aniso) == 0
    assert adaptive_iterations(opt, s, torch.tensor([0.0145, 0.015, 0.0155], dtype=torch.float64)) == 0
    assert adaptive_iterations(opt, aniso, aniso) == 0  # a per-axis sigma already at the data's ratio


def test_adaptive_sigma_tightens_the_fit_of_clean_input(tiny_model, test_truth):
    """Clean joints with a leg missing in every frame: the second pass (a smaller sigma, more iterations)
    fits the visible points closer than the fit without it; it is timed as its own stage."""
    sim = _sim(tiny_model, test_truth[::3], CLEAN_ONE_LEG)
    vis = ~sim.occluded
    base = fit_to_joints(tiny_model, sim.joints, sim.confidence, hypotheses=2, adaptive_sigma=0.0)
    tight = fit_to_joints(tiny_model, sim.joints, sim.confidence, hypotheses=2, adaptive_sigma=0.6, adaptive_iter=20)
    e0 = np.linalg.norm(base.joints - sim.truth, axis=-1)[vis].mean()
    e1 = np.linalg.norm(tight.joints - sim.truth, axis=-1)[vis].mean()
    assert e1 < 0.9 * e0, (e0, e1)
    assert "adaptive" in tight.timings and "adaptive" not in base.timings
    assert np.isfinite(tight.joints).all() and np.isfinite(tight.objective).all()


def test_adaptive_sigma_is_a_no_op_on_noisy_input_and_with_no_iterations(tiny_model, test_truth):
    """Where ``k * s >= sigma`` (noise of 20-40 mm, k = 1 against sigma = 15 mm) and no per-axis pass
    (``adaptive_axes`` off, or 0 iterations of it), or ``adaptive_iter = 0``, the fit is exactly the one
    without it (``adaptive_sigma=0``)."""
    sim = _sim(tiny_model, test_truth[::4], "default")
    base = fit_to_joints(tiny_model, sim.joints, sim.confidence, hypotheses=2, adaptive_sigma=0.0)
    assert FitOptions().adaptive_sigma > 0  # the default acts where the data say so
    for kw in ({"adaptive_axes": False}, {"adaptive_axes_iter": 0}, {"adaptive_sigma": 1.0, "adaptive_axes": False},
               {"adaptive_sigma": 0.6, "adaptive_iter": 0, "adaptive_axes": False}):
        other = fit_to_joints(tiny_model, sim.joints, sim.confidence, hypotheses=2, **kw)
        assert np.array_equal(other.joints, base.joints), kw
        assert "adaptive" not in other.timings


def test_per_axis_pass_runs_on_the_protocols_anisotropic_noise(tiny_model, test_truth):
    """The protocol's noise (20, 20, 40 mm): ``adaptive_axes`` (opt-in) runs the per-axis pass (timed as
    "adaptive"), unlike the scalar estimate of the default, and gives finite joints and objectives."""
    sim = _sim(tiny_model, test_truth[::4], "default")
    assert not FitOptions().adaptive_axes
    fit = fit_to_joints(tiny_model, sim.joints, sim.confidence, hypotheses=2, adaptive_axes=True)
    assert "adaptive" in fit.timings
    assert np.isfinite(fit.joints).all() and np.isfinite(fit.objective).all()


@pytest.mark.parametrize("kw, match", [({"adaptive_sigma": -0.1}, "adaptive_sigma"),
                                       ({"adaptive_axes": "yes"}, "adaptive_axes"),
                                       ({"adaptive_axes_iter": -1}, "adaptive_axes_iter"),
                                       ({"sigma": (0.01, 0.02)}, "sigma"),
                                       ({"sigma": (0.01, 0.0, 0.02)}, "sigma"),
                                       ({"sigma": (0.01, float("nan"), 0.02)}, "sigma"),
                                       ({"sigma": "0.01"}, "sigma"),
                                       ({"adaptive_sigma": float("nan")}, "adaptive_sigma"),
                                       ({"adaptive_iter": -1}, "adaptive_iter"),
                                       ({"adaptive_iter": 2.5}, "adaptive_iter")])
def test_bad_adaptive_options_are_clear_errors(tiny_model, kw, match):
    X = np.zeros((1, tiny_model.skeleton.num_joints, 3))
    with pytest.raises(ValueError, match=match):
        fit_to_joints(tiny_model, X, **kw)
