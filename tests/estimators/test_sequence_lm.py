"""The Levenberg-Marquardt window solver of the whole-clip fit (estimators.sequence_lm): its Jacobians and
gradient against autograd, the block-banded solve against a dense one, honest steps (the true objective
decides), an objective no worse than L-BFGS's on a small window, bad options."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

import estimators.sequence_lm as LM
from estimators.fit_options import FitOptions
from estimators.sequence import SequenceOptions, fit_sequence, sequence_start


@pytest.fixture(scope="module")
def clip(gait_clips, tiny_model):
    """16 frames of a held-out gait at 20 fps with noise and the front left leg hidden for 6 frames."""
    from estimators.simulate import point_parts

    sk = tiny_model.skeleton
    leg = np.asarray(point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents), dtype=object) == "front_left_leg"
    truth = gait_clips[4].positions(include_end_sites=True)[:16]
    X = truth + np.random.default_rng(0).normal(scale=0.01, size=truth.shape)
    X[5:11][:, leg] = np.nan
    return X


def _spy(monkeypatch):
    """Record the window's terms and objective when ``fit_sequence`` calls the LM solver."""
    real = LM.lm_window
    seen: dict = {"real": real}

    def spy(terms, objective, z, R, t, **kw):
        seen.update(terms=terms, objective=objective, start=(z, R, t))
        stats: dict = {}
        out = real(terms, objective, z, R, t, stats=stats, **kw)
        seen.update(stats=stats, end=out)
        return out

    monkeypatch.setattr(LM, "lm_window", spy)
    return seen


def _options(**seq):
    return FitOptions(sequence=True, starts=2, hypotheses=2,
                      sequence_options={"fps": 20.0, "window": 40, "overlap": 8, **seq})


@pytest.mark.parametrize(("hidden", "unseen"), [(False, 1.0), (True, 0.3), (False, 0.1)])
def test_gradient_and_kinematics_match_autograd(tiny_model, gait_clips, clip, monkeypatch, hidden, unseen):
    from estimators.temporal_prior import HiddenLeafPrior

    seen = _spy(monkeypatch)
    hp = HiddenLeafPrior.from_clips(tiny_model, gait_clips[:3], fps=20.0, offsets=(-2, 0, 2)) if hidden else None
    opt = _options(solver="lm", iters=1, hidden_prior=hp, hidden_temporal=unseen)
    fit_sequence(tiny_model, clip, options=opt)
    terms, objective = seen["terms"], seen["objective"]
    z, R, t = seen["start"]
    with torch.no_grad():
        lin = LM.linearise(terms, z, R, t)
    d0 = torch.zeros(t.shape[0], terms.prob.n, dtype=t.dtype, requires_grad=True)
    objective(*LM._apply(terms.prob, z, R, t, d0)).backward()
    # the model's gradient in the full variables: latents, V (reduced residual) + its null part, transform
    nl, r = lin.nlat, lin.V.shape[2]
    ge = (lin.V @ lin.g[:, nl:nl + r, None])[..., 0] + lin.g_null
    g = torch.cat([lin.g[:, :nl], ge, lin.g[:, nl + r:]], 1)
    assert torch.allclose(g, d0.grad, rtol=1e-3, atol=1e-4 * float(d0.grad.abs().max()))
    if unseen < 1:  # the hidden leg's temporal terms are weighted down, the others not
        vf, af = seen["terms"].vel_factor, seen["terms"].acc_factor
        assert (vf == unseen).any() and (vf == 1).any() and (af == unseen).any() and (af == 1).any()
    if hidden:  # the penalty is in the window, and its leg's joints get every direction of the residual
        assert seen["terms"].hidden is not None and lin.V.shape[2] > 3 * tiny_model.skeleton.num_joints + 1
    # forward kinematics' Jacobian against forward-mode AD of the body's points
    kin = LM.terms_kin(terms)
    F = terms.prob.decoder.features(z)[:3].detach()
    pts, dP = kin(F)
    want = torch.func.vmap(torch.func.jacfwd(lambda f: terms.prob.f.body.points(f[None])[0]))(F)
    assert torch.allclose(pts, terms.prob.f.body.points(F)) and torch.allclose(dP, want, atol=1e-9)


def test_block_banded_solve_matches_a_dense_solve():
    g = torch.Generator().manual_seed(0)
    T, n = 7, 4
    G = torch.randn(T * n + 5, T * n, generator=g, dtype=torch.float64)
    band = (torch.arange(T * n)[:, None] // n - torch.arange(T * n)[None, :] // n).abs() <= 2
    H = (G.T @ G + T * n * torch.eye(T * n, dtype=torch.float64)) * band  # block-pentadiagonal, SPD
    blocks = H.reshape(T, n, T, n).permute(0, 2, 1, 3)
    H0 = torch.stack([blocks[k, k] for k in range(T)])
    H1 = torch.stack([blocks[k, k + 1] for k in range(T - 1)])
    H2 = torch.stack([blocks[k, k + 2] for k in range(T - 2)])
    b = torch.randn(T, n, generator=g, dtype=torch.float64)
    want = torch.linalg.solve(H, b.reshape(-1))
    x = LM.block_banded_solve(H0, H1, H2, b)
    assert torch.allclose(x.reshape(-1), want, atol=1e-10)
    x32 = LM.block_banded_solve(H0, H1, H2, b, torch.float32)  # a float32 factor, refined once in float64
    assert x32.dtype == torch.float64 and torch.allclose(x32.reshape(-1), want, atol=1e-9)
    with pytest.raises(np.linalg.LinAlgError, match="positive definite"):
        LM.block_banded_solve(-H0, H1, H2, b)


def test_a_step_that_raises_the_objective_is_rejected(tiny_model, clip, monkeypatch):
    seen = _spy(monkeypatch)
    fit_sequence(tiny_model, clip, options=_options(solver="lm", iters=2))
    terms, objective = seen["terms"], seen["objective"]
    z, R, t = seen["start"]
    assert seen["stats"]["objective"][-1] < seen["stats"]["objective"][0]  # the real objective went down
    f0 = float(objective(z, R, t))
    stats: dict = {}

    def worse(z1, R1, t1):  # the arbiter says every other point is worse than the start
        same = torch.equal(t1, t) and torch.equal(R1, R) and all(torch.equal(z1[k], z[k]) for k in z)
        return torch.tensor(f0 if same else f0 + 1.0, dtype=torch.float64)

    z2, R2, t2 = seen["real"](terms, worse, z, R, t, iters=3, stats=stats)
    assert stats["rejected"] >= 1 and stats["objective"] == [f0]
    assert torch.equal(t2, t) and torch.equal(R2, R) and all(torch.equal(z2[k], z[k]) for k in z)


def test_lm_reaches_an_objective_no_worse_than_lbfgs(tiny_model, clip, monkeypatch):
    start = sequence_start(tiny_model, clip, options=_options())
    seen = _spy(monkeypatch)
    fit_sequence(tiny_model, clip, options=_options(solver="lm", iters=15), start=start)
    objective = seen["objective"]
    f_lm = seen["stats"]["objective"][-1]
    res = fit_sequence(tiny_model, clip, options=_options(solver="lbfgs", iters=100), start=start)
    dims = seen["terms"].prob.dims
    z = {k: torch.as_tensor(res.latents[k], dtype=torch.float64) for k in dims}
    with torch.no_grad():
        f_lbfgs = float(objective(z, torch.as_tensor(res.rotation), torch.as_tensor(res.translation)))
    assert np.isfinite(f_lm) and f_lm <= f_lbfgs * (1 + 1e-6)
    assert f_lm < seen["stats"]["objective"][0]


def test_hidden_penalty_residual_form():
    from estimators.temporal_prior import HiddenLeafPrior

    hp = object.__new__(HiddenLeafPrior)
    hp.weight = 10.0
    hp.conditional = types.SimpleNamespace(scale=torch.linspace(0.5, 2.0, 6, dtype=torch.float64))
    tg = {"leg": (torch.tensor([1, 2]), torch.tensor([0, 3]), torch.ones(2, 2, dtype=torch.float64))}
    fn = hp.penalty(tg, 4, torch.float64, 6)
    f = torch.randn(4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    frames = torch.arange(4)
    cols, r, s = fn.residuals(f, frames)
    assert torch.equal(cols, torch.tensor([0, 3]))
    assert torch.allclose(0.5 * (r * r).sum(-1), fn(f, frames))
    J = torch.func.jacfwd(lambda x: fn.residuals(x, frames)[1])(f)  # (4, 2, 4, 6)
    want = torch.zeros_like(J)
    for b in range(4):
        want[b, [0, 1], b, [0, 3]] = s[b]
    assert torch.allclose(J, want)


def test_auto_falls_back_to_lbfgs_where_lm_cannot(tiny_model):
    from estimators.baselines import PCAPrior
    from estimators.decoding import make_decoder

    assert LM.lm_supported(make_decoder(tiny_model.prior, "all"))
    Y = torch.randn(30, tiny_model.prior.num_columns, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    pca = make_decoder(PCAPrior(Y, 3), "latent")
    assert not LM.lm_supported(pca)
    with pytest.raises(ValueError, match="tree H-GPLVM"):
        LM.lm_window(types.SimpleNamespace(prob=types.SimpleNamespace(decoder=pca)), None, {}, None, None)


def test_solver_options_are_checked():
    assert SequenceOptions.from_mapping({"solver": "lm"}).solver == "lm"
    assert SequenceOptions().window_solver == "lm" and SequenceOptions().window_iters == 10  # "auto"
    assert SequenceOptions(dynamics_weight=1.0).window_solver == "lbfgs"  # a dynamics term: L-BFGS
    assert SequenceOptions(solver="lbfgs").window_iters == 100 and SequenceOptions(solver="lm").window_iters == 10
    assert SequenceOptions(solver="lm", iters=3).window_iters == 3
    assert SequenceOptions().window_joint_accel == 6.0 and SequenceOptions(solver="lbfgs").window_joint_accel == 9.0
    assert SequenceOptions(joint_accel=0.0).window_joint_accel == 0.0
    with pytest.raises(ValueError, match="iters"):
        SequenceOptions.from_mapping({"solver": "lm", "iters": 0})
    with pytest.raises(ValueError, match="solver must be"):
        SequenceOptions.from_mapping({"solver": "newton"})
    with pytest.raises(ValueError, match="no dynamics term"):
        SequenceOptions.from_mapping({"solver": "lm", "dynamics_weight": 1.0})
    with pytest.raises(ValueError, match="hidden_temporal"):
        SequenceOptions.from_mapping({"hidden_temporal": 1.5})


def test_unseen_factors_cover_only_terms_without_data():
    from estimators.sequence import unseen_factors

    w = torch.ones(6, 2, dtype=torch.float64)
    w[1:4, 0] = 0.0  # point 0 unseen in frames 1..3
    vel, acc = unseen_factors(w, 0.1)
    assert vel[:, 0].tolist() == [1.0, 0.1, 0.1, 1.0, 1.0] and acc[:, 0].tolist() == [1.0, 0.1, 1.0, 1.0]
    assert (vel[:, 1] == 1).all() and (acc[:, 1] == 1).all() and unseen_factors(w, 1.0) == (None, None)
