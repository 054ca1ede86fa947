"""fit_to_joints: gradients against finite differences, the batched optimiser, recovery of known poses
and transforms, robustness, bad input, flagged frames, BVH output, shapes and sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from estimators.alignment import kabsch, yaw_align, yaw_align_pairs, yaw_fit_pairs, yaw_rotation
from estimators.decoding import GPMean, TreeDecoder
from estimators.dog import DogModel
from estimators.fit_problem import Fitter, StageProblem
from estimators.fitting import FitOptions, fit_to_joints
from estimators.simulate import NoiseModel, point_parts, simulate_network
from estimators.weights import fitting_weights
from skeleton import dogs, forward_kinematics, read_bvh
from skeleton.rotations import axis_angle_to_matrix


def _yaw(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _training_joints(model: DogModel, idx: np.ndarray) -> np.ndarray:
    """Joints (with end sites) of the model's training latents decoded with every node free."""
    dec = TreeDecoder(model.prior, "all")
    z = {k: v[torch.as_tensor(idx)] for k, v in model.prior.latents.items()}
    with torch.no_grad():
        R, root = model.layout.from_features(dec.features(z))
        return forward_kinematics(model.skeleton, R, root, include_end_sites=True).numpy()


# ---------------------------------------------------------------------------------------------- gradients
def test_gradients_of_decode_and_fk_match_finite_differences(tiny_model):
    """The whole objective (GP decode of every node, features -> rotations -> FK, rigid transform, robust
    loss, tree prior) has the gradient of its finite differences, in float64."""
    rng = np.random.default_rng(0)
    idx = np.array([3, 40])
    X = _training_joints(tiny_model, idx) @ _yaw(0.7).T + np.array([0.3, 0.1, 1.5])
    X = X + rng.normal(scale=0.02, size=X.shape)
    for loss in ("squared", "huber", "geman_mcclure"):
        opt = FitOptions(loss=loss, loss_scale=1.5)
        W = fitting_weights(X, tiny_model.skeleton)
        fitter = Fitter(tiny_model, X, W, tiny_model.skeleton, opt)
        dec = TreeDecoder(tiny_model.prior, "all", residual=2.0)
        z = {k: v[torch.as_tensor(idx)] + 0.05 for k, v in tiny_model.prior.latents.items()}
        z["residual"] = 0.01 * torch.randn(2, tiny_model.layout.num_columns, dtype=torch.float64,
                                           generator=torch.Generator().manual_seed(3))
        dec.set_reference(z)
        R0 = torch.as_tensor(_yaw(0.6)).expand(2, 3, 3).clone()
        prob = StageProblem(fitter, dec, torch.arange(2), R0)
        x = prob.pack(z, torch.tensor([[0.3, 0.1, 1.5], [0.32, 0.1, 1.45]], dtype=torch.float64))
        x = (x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=x.dtype))
        x.requires_grad_(True)
        rows = torch.arange(2)
        assert torch.autograd.gradcheck(lambda v, p=prob, r=rows: p(v, r), (x,), eps=1e-6, atol=1e-5, rtol=1e-4)
    # full rotation and the root-only decoder as well
    dec = TreeDecoder(tiny_model.prior, "root")
    z = {"root": tiny_model.prior.latents["root"][torch.as_tensor(idx)] + 0.1}
    fitter = Fitter(tiny_model, X, W, tiny_model.skeleton, FitOptions(rotation="full"))
    prob = StageProblem(fitter, dec, torch.arange(2), R0)
    x = prob.pack(z, torch.zeros(2, 3, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: prob(v, torch.arange(2)), (x,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gp_mean_matches_the_node_and_its_gradient(tiny_model):
    post = tiny_model.prior.posteriors()
    g = torch.Generator().manual_seed(0)
    for name in ("root", "legs", "front_left_leg"):
        node = tiny_model.prior.nodes[name]
        x = torch.randn(7, node.latent_dim, generator=g, dtype=torch.float64)
        ref, _ = node.predict(post[name], x, with_var=False)
        fast = GPMean(tiny_model.prior, name)
        assert torch.allclose(fast(x), ref, atol=1e-10)
        xr = x[:2].clone().requires_grad_(True)
        assert torch.autograd.gradcheck(fast, (xr,))
        f32 = GPMean(tiny_model.prior, name, torch.float32)
        assert float((f32(x) - ref).detach().abs().max()) < 1e-3 * max(1.0, float(ref.abs().max()))


def test_rotvec_kabsch_and_yaw_alignment():
    g = torch.Generator().manual_seed(2)
    w = torch.randn(5, 3, generator=g, dtype=torch.float64)
    R = axis_angle_to_matrix(w)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-12)
    assert torch.allclose(axis_angle_to_matrix(torch.zeros(1, 3, dtype=torch.float64)), torch.eye(3, dtype=torch.float64))
    q = torch.randn(5, 9, 3, generator=g, dtype=torch.float64)
    t = torch.randn(5, 3, generator=g, dtype=torch.float64)
    a = q @ R.transpose(-1, -2) + t[:, None]
    Rk, tk = kabsch(a, torch.ones(5, 9, dtype=torch.float64), q)
    assert torch.allclose(Rk, R, atol=1e-9) and torch.allclose(tk, t, atol=1e-9)
    # closed-form yaw: against a brute-force search over the angle
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    Q = torch.randn(6, 9, 3, generator=g, dtype=torch.float64)
    A = torch.randn(2, 9, 3, generator=g, dtype=torch.float64)
    wts = torch.rand(2, 9, generator=g, dtype=torch.float64)
    E, theta, _ = yaw_align(A, wts, Q, u)
    angles = torch.linspace(-math.pi, math.pi, 20001, dtype=torch.float64)
    for b in range(2):
        for n in range(6):
            Ra = axis_angle_to_matrix(angles[:, None] * u)
            P = Q[n] @ Ra.transpose(-1, -2)  # (K, 9, 3)
            W = wts[b].sum()
            a0 = (wts[b, :, None] * A[b]).sum(0) / W
            p0 = (wts[b, None, :, None] * P).sum(1) / W
            e = (wts[b] * ((P - p0[:, None] - (A[b] - a0)) ** 2).sum(-1)).sum(-1)
            k = int(e.argmin())
            assert abs(float(E[b, n]) - float(e[k])) < 1e-5 * (1 + float(e[k]))
            assert abs(math.remainder(float(theta[b, n]) - float(angles[k]), 2 * math.pi)) < 1e-3


# ---------------------------------------------------------------------------------------------- recovery
def test_recovers_training_poses_under_an_unknown_rigid_transform(tiny_model):
    idx = np.array([0, 17, 33, 50, 77])
    with torch.no_grad():  # the stored training poses (what the nearest neighbour picks from)
        R, root = tiny_model.layout.from_features(tiny_model.training_features()[torch.as_tensor(idx)])
        stored = forward_kinematics(tiny_model.skeleton, R, root, include_end_sites=True).numpy()
    for free in ("all", "none"):
        pose = stored if free == "none" else _training_joints(tiny_model, idx)
        truth = pose @ _yaw(2.1).T + np.array([1.2, -0.3, 2.5])
        fit = fit_to_joints(tiny_model, truth, free=free)
        err = np.linalg.norm(fit.joints - truth, axis=-1)
        if free == "none":  # the very training pose, rigidly aligned
            assert err.max() < 1e-6
        else:  # MAP with the prior: within a few mm of the exact pose (the noise scale is 30 mm)
            e_map = np.linalg.norm(fit.map_joints - truth, axis=-1)
            assert e_map.mean() < 4e-3 and e_map.max() < 1.5e-2, (e_map.mean(), e_map.max())
            assert err.mean() < 6e-3, err.mean()  # the mean of the hypotheses
        assert not fit.flagged.any() and np.isfinite(fit.objective).all()
    # any rotation, not only about the vertical
    R = axis_angle_to_matrix(torch.tensor([0.4, -1.0, 0.7], dtype=torch.float64)).numpy()
    tilted = _training_joints(tiny_model, idx) @ R.T + np.array([0.1, 0.2, 3.0])
    fit = fit_to_joints(tiny_model, tilted, free="all", rotation="full")
    err = np.linalg.norm(fit.map_joints - tilted, axis=-1)
    assert err.mean() < 4e-3 and err.max() < 1.5e-2
    assert np.allclose(fit.rotation[0], R, atol=3e-2)


def test_fit_beats_raw_input_on_visible_joints_and_keeps_bone_lengths(tiny_model, test_truth):
    sk = tiny_model.skeleton
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(test_truth, pp, "default", seed=4)
    fit = fit_to_joints(tiny_model, sim.joints, sim.confidence, hypotheses=2)
    vis = ~sim.occluded
    e_fit = np.linalg.norm(fit.joints - sim.truth, axis=-1)
    e_raw = np.linalg.norm(np.nan_to_num(sim.joints) - sim.truth, axis=-1)
    assert e_fit[vis].mean() < 0.8 * e_raw[vis].mean()
    assert np.isfinite(fit.joints).all()
    # the combined pose is a pose of the skeleton: bone lengths exact
    P = fit.joints.shape[1]
    parents = np.concatenate([[-1], sk.parents[1:], sk.end_site_parents])[:P]
    L = np.concatenate([sk.bone_lengths(), sk.end_site_lengths()])[:P]
    LN = np.linalg.norm(fit.joints[:, 1:] - fit.joints[:, parents[1:]], axis=-1)
    assert np.allclose(LN, L[1:], atol=1e-9)
    # the best hypothesis decodes from the reported latents (every node's, and the feature residual)
    assert set(fit.latents) == set(tiny_model.prior.nodes) | {"residual"}
    dec = TreeDecoder(tiny_model.prior, "all", residual=FitOptions().residual)
    with torch.no_grad():
        Y = dec.features({k: torch.as_tensor(v) for k, v in fit.latents.items()})
        R, root = tiny_model.layout.from_features(Y)
        pts = forward_kinematics(sk, R, root, include_end_sites=True).numpy()
    mapped = np.einsum("tij,tpj->tpi", fit.rotation, pts) + fit.translation[:, None]
    assert np.allclose(mapped, fit.map_joints, atol=1e-4)  # the fit decodes in float32


def test_robust_loss_resists_outliers(tiny_model):
    idx = np.arange(0, 80, 8)
    truth = _training_joints(tiny_model, idx) @ _yaw(-0.4).T + np.array([0.0, 0.0, 2.0])
    X = truth.copy()
    rng = np.random.default_rng(1)
    X[:, 10] += rng.normal(size=(len(idx), 3)) * 0.4  # one joint 40 cm off in every frame
    X[:, 5] += 0.3
    err = {}
    for loss in ("squared", "huber", "geman_mcclure"):
        fit = fit_to_joints(tiny_model, X, loss=loss, w2_rule="none")
        good = np.ones(X.shape[1], dtype=bool)
        good[[5, 10]] = False
        err[loss] = np.linalg.norm(fit.joints - truth, axis=-1)[:, good].mean()
    assert err["huber"] < err["squared"] and err["geman_mcclure"] < err["squared"]


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input_is_a_clear_error(tiny_model):
    X = _training_joints(tiny_model, np.array([1, 2]))
    with pytest.raises(ValueError, match="points per frame"):
        fit_to_joints(tiny_model, X[:, :20])
    with pytest.raises(ValueError, match="shape"):
        fit_to_joints(tiny_model, X[..., :2])
    with pytest.raises(ValueError, match="numeric"):
        fit_to_joints(tiny_model, [["a"]])
    bad = X.copy()
    bad[1, 4, 2] = np.inf
    with pytest.raises(ValueError, match="joint 4 of frame 1 has an infinite"):
        fit_to_joints(tiny_model, bad)
    bad = X.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="some NaN"):
        fit_to_joints(tiny_model, bad)
    with pytest.raises(ValueError, match="confidence must have shape"):
        fit_to_joints(tiny_model, X, np.ones((2, 5)))
    with pytest.raises(ValueError, match="negative"):
        fit_to_joints(tiny_model, X, -np.ones(X.shape[:2]))
    with pytest.raises(ValueError, match="no frame"):
        fit_to_joints(tiny_model, np.full_like(X, np.nan))
    with pytest.raises(ValueError, match="unknown fit options"):
        fit_to_joints(tiny_model, X, starts_per_frame=3)
    with pytest.raises(ValueError, match="free must be"):
        fit_to_joints(tiny_model, X, free="leaves")
    rgbd = dogs.rgbd_dog_skeleton()
    with pytest.raises(ValueError, match="not the one the model was trained on"):
        fit_to_joints(tiny_model, X, skeleton=rgbd)
    # options that were taken wrongly or dropped without a word
    with pytest.raises(ValueError, match="sequence must be True or False"):
        fit_to_joints(tiny_model, X, sequence="False")  # a truthy string: it ran the whole-clip path
    with pytest.raises(ValueError, match="conditional_adaptive needs conditional_neighbours"):
        fit_to_joints(tiny_model, X, conditional_adaptive=True)
    with pytest.raises(ValueError, match="conditional_neighbours must be an integer"):
        fit_to_joints(tiny_model, X, conditional_neighbours=2.7)
    with pytest.raises(ValueError, match="needs sequence=True"):
        fit_to_joints(tiny_model, X, smoothness=2.0)
    with pytest.raises(ValueError, match=r"sequence_options \['window'\] belong to the whole-clip fit"):
        fit_to_joints(tiny_model, X, sequence_options={"window": 60})  # ignored per frame before
    with pytest.raises(ValueError, match="unknown sequence options"):
        fit_to_joints(tiny_model, X, sequence_options={"windw": 60})
    with pytest.raises(ValueError, match="starts <= candidates"):
        fit_to_joints(tiny_model, X, starts=32, candidates=16)  # ran 16 starts


def test_a_frame_without_enough_joints_is_flagged_not_nan(tiny_model):
    X = _training_joints(tiny_model, np.array([5, 6, 7, 8])) @ _yaw(0.3).T + np.array([0.0, 0.0, 1.0])
    X[1] = np.nan  # all joints missing
    X[2, 3:] = np.nan  # only three visible
    fit = fit_to_joints(tiny_model, X, min_visible=6)
    assert fit.flagged.tolist() == [False, True, True, False]
    assert np.isfinite(fit.joints).all() and np.isnan(fit.objective[1:3]).all()
    assert np.allclose(fit.joints[1], fit.joints[0]) or np.allclose(fit.joints[1], fit.joints[3])


# ---------------------------------------------------------------------------------------------- outputs
def test_bvh_writer_round_trip(tiny_model, tmp_path):
    X = _training_joints(tiny_model, np.array([10, 11, 12])) @ _yaw(1.0).T + np.array([0.5, 0.0, 2.0])
    fit = fit_to_joints(tiny_model, X, free="root")
    path = tmp_path / "fit.bvh"
    fit.write_bvh(path, fps=20.0)
    m = read_bvh(path)
    assert m.num_frames == 3 and m.skeleton.names == tiny_model.skeleton.names
    assert np.allclose(m.positions(include_end_sites=True), fit.joints, atol=1e-5)
    fit.save_npz(tmp_path / "fit.npz")
    with np.load(tmp_path / "fit.npz") as f:
        assert np.allclose(f["joints"], fit.joints) and "latent_root" in f


def test_model_file_path_is_accepted(tiny_model, tmp_path):
    path = tmp_path / "m.safetensors"
    tiny_model.save(path)
    X = _training_joints(tiny_model, np.array([2]))
    a = fit_to_joints(tiny_model, X, free="root")
    b = fit_to_joints(path, X, free="root")
    assert np.allclose(a.joints, b.joints, atol=1e-9)


def test_sequence_smoothness_reduces_jitter(tiny_model, gait_clips):
    truth = gait_clips[4].slice(0, 12).positions(include_end_sites=True)
    sk = tiny_model.skeleton
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(truth, pp, NoiseModel(outlier_rate=0.0, occlusion_rate=0.0), seed=2)
    plain = fit_to_joints(tiny_model, sim.joints, sequence=True, fine_iter=15)
    smooth = fit_to_joints(tiny_model, sim.joints, sequence=True, smoothness=20.0, fine_iter=15, smooth_iter=20)

    def jitter(j):
        return np.linalg.norm(j[2:] - 2 * j[1:-1] + j[:-2], axis=-1).mean()

    assert jitter(smooth.joints) < jitter(plain.joints)
    warm = fit_to_joints(tiny_model, sim.joints[-2:], init=plain, fine_iter=5)
    assert np.isfinite(warm.joints).all()


def test_shape_estimation_moves_bone_lengths_towards_the_dog(tiny_model):
    from skeleton.shape import ShapeModel

    shape = ShapeModel.default_dog(dogs.mann_skeleton())
    c = np.zeros(shape.num_components)
    c[0] = 2.0  # a clearly larger dog
    big = shape.apply(tiny_model.skeleton, c)
    dec = TreeDecoder(tiny_model.prior, "all")
    z = {k: v[:6] for k, v in tiny_model.prior.latents.items()}
    with torch.no_grad():
        R, root = tiny_model.layout.from_features(dec.features(z))
        J = big.num_joints
        X = forward_kinematics(big, R, root, include_end_sites=True).numpy() @ _yaw(0.5).T
    fit = fit_to_joints(tiny_model, X, estimate_shape=True, free="root")
    L_true = np.concatenate([big.bone_lengths(), big.end_site_lengths()])
    L_ref = np.concatenate([tiny_model.skeleton.bone_lengths(), tiny_model.skeleton.end_site_lengths()])
    L_fit = np.concatenate([fit.skeleton.bone_lengths(), fit.skeleton.end_site_lengths()])
    assert np.abs(L_fit - L_true).mean() < 0.5 * np.abs(L_ref - L_true).mean()
    assert fit.shape_coefficients is not None and fit.shape_coefficients.shape == (shape.num_components,)
    assert J == fit.skeleton.num_joints


def test_baseline_priors_fit_through_the_same_code(tiny_model, test_truth):
    from estimators.baselines import pca_model, pose_library

    sk = tiny_model.skeleton
    pp = point_parts(tiny_model.layout.parts, sk.names, sk.end_site_parents)
    sim = simulate_network(test_truth, pp, "clean", seed=0)
    pca = pca_model(tiny_model, 6)
    for m, free in ((pca, "root"), (pose_library(tiny_model), "none")):
        fit = fit_to_joints(m, sim.joints, sim.confidence, free=free)
        assert np.isfinite(fit.joints).all()
        assert np.linalg.norm(fit.joints - sim.truth, axis=-1).mean() < 0.1
    with pytest.raises(ValueError, match="pose library"):
        fit_to_joints(pose_library(tiny_model), sim.joints, free="all")


def test_a_root_only_coarse_stage_hands_over_to_the_residual_stage(tiny_model):
    # coarse_iter > 0 runs a root-only stage first; its latents have no feature residual, which the
    # all-latent stage (residual > 0 by default) needs: it starts from a zero residual
    idx = np.array([5, 40])
    truth = _training_joints(tiny_model, idx) @ _yaw(0.7).T + np.array([0.3, 0.1, 2.0])
    fit = fit_to_joints(tiny_model, truth, free="all", coarse_iter=3)
    assert fit.map_joints.shape == truth.shape and np.isfinite(fit.objective).all()
    assert np.linalg.norm(fit.map_joints - truth, axis=-1).mean() < 1e-2


# ---------------------------------------------------------------------------------------------- hidden leaves
def _hide_leaf(model: DogModel, W: np.ndarray, leaf: str) -> np.ndarray:
    sk = model.skeleton
    pp = point_parts(model.layout.parts, sk.names, sk.end_site_parents)[:W.shape[1]]
    W = W.copy()
    W[:, pp == leaf] = 0.0
    return W


def test_missing_mode_adds_the_hidden_leafs_log_variance(tiny_model):
    """A leaf is hidden exactly when no weighted point depends on its columns; ``missing="mode"`` adds
    ``d/2 log v(x)`` of the hidden leaves only (the node's own mode density), with the right gradient."""
    prior = tiny_model.prior
    leaves = list(prior.spec.leaves)
    leg = "back_left_leg"
    idx = np.array([3, 40])
    X = _training_joints(tiny_model, idx)
    W = _hide_leaf(tiny_model, fitting_weights(X, tiny_model.skeleton), leg)
    W[1] = fitting_weights(X, tiny_model.skeleton)[1]  # frame 1 sees everything
    fitter = Fitter(tiny_model, X, W, tiny_model.skeleton, FitOptions(missing="mode"))
    dec = TreeDecoder(prior, "all", missing="mode")
    hidden = fitter.hidden_leaves(dec.leaf_columns(), torch.arange(2))
    assert hidden[0].tolist() == [n == leg for n in leaves] and not hidden[1].any()
    z = {k: v[torch.as_tensor(idx)] + 0.05 for k, v in prior.latents.items()}
    dec.set_reference(z)
    base = TreeDecoder(prior, "all")
    base.set_reference(z)
    extra = dec.neg_log_prior(z, hidden) - base.neg_log_prior(z)
    node, post = prior.nodes[leg], prior.posteriors()[leg]
    d = post.alpha.shape[1]
    none = torch.zeros(1, d, dtype=torch.bool)
    mode = node.predictive_log_density(post, z[leg][:1], torch.zeros(1, d, dtype=torch.float64), none,
                                       missing="mode")
    assert torch.allclose(extra[0], -mode[0] - 0.5 * d * math.log(2 * math.pi), atol=1e-9)
    assert float(extra[1].detach()) == 0.0
    # the objective with the term has the gradient of its finite differences; the variance is a small
    # difference of O(1) numbers (Kinv of an ill-conditioned K), so the differences take a step of 1e-4
    dec.set_reference(z)
    R0 = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone()
    prob = StageProblem(fitter, dec, torch.arange(2), R0)
    x = prob.pack(z, torch.zeros(2, 3, dtype=torch.float64))
    x = (x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=x.dtype))
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: prob(v, torch.arange(2)), (x,), eps=1e-4, atol=1e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="missing"):
        fit_to_joints(tiny_model, X, missing="bogus")


def test_fit_with_missing_mode_keeps_a_hidden_leg_where_its_gp_is_confident(tiny_model, test_truth):
    """With one leg unseen, ``missing="mode"`` fits finite poses whose hidden leaf latent has a predictive
    variance no larger (mean over frames) than the default's."""
    X = test_truth[::4]
    prior = tiny_model.prior
    leg = "back_left_leg"
    W = _hide_leaf(tiny_model, fitting_weights(X, tiny_model.skeleton), leg)
    conf = (W > 0).astype(np.float64)
    v = {}
    for missing in ("marginal", "mode"):
        fit = fit_to_joints(tiny_model, np.where(conf[..., None] > 0, X, np.nan), conf, missing=missing,
                            hypotheses=1)
        assert np.isfinite(fit.joints).all()
        node, post = prior.nodes[leg], prior.posteriors()[leg]
        with torch.no_grad():
            _, var = node.predict(post, torch.as_tensor(fit.latents[leg], dtype=torch.float64), include_noise=True)
        v[missing] = float(var.log().mean())
    assert v["mode"] <= v["marginal"] + 1e-9


def test_missing_conditional_swaps_the_hidden_leafs_parent_term_for_the_particle_conditional(tiny_model):
    """``missing="conditional"``: a hidden leaf leaves its parent's term of the tree prior and adds
    ``-log p(x_leaf | other leaves)`` of :class:`hgplvm.conditional.LeafConditional`; a frame that sees every
    leaf keeps the tree prior. ``conditional_mean`` fits finite poses; bad options are refused."""
    prior = tiny_model.prior
    leg = "back_left_leg"
    idx = np.array([3, 40])
    X = _training_joints(tiny_model, idx)
    W = _hide_leaf(tiny_model, fitting_weights(X, tiny_model.skeleton), leg)
    W[1] = fitting_weights(X, tiny_model.skeleton)[1]
    fitter = Fitter(tiny_model, X, W, tiny_model.skeleton, FitOptions(missing="conditional"))
    dec = TreeDecoder(prior, "all", missing="conditional", conditional={"bandwidth": 2.0})
    hidden = fitter.hidden_leaves(dec.leaf_columns(), torch.arange(2))
    z = {k: v[torch.as_tensor(idx)] + 0.05 for k, v in prior.latents.items()}
    base = TreeDecoder(prior, "all")
    for d in (dec, base):
        d.set_reference(z)
    parent = prior.spec.parents(leg)[0]
    share = 0.5 * ((z[leg] - base._children(parent, z[parent])[leg]) ** 2).sum(-1) / base._variance(parent, z[parent])
    want = base.neg_log_prior(z) - share - dec.conditional.log_density({k: z[k] for k in dec.conditional.leaves}, hidden)
    got = dec.neg_log_prior(z, hidden)
    assert torch.allclose(got[0], want[0], atol=1e-9)
    assert torch.allclose(got[1], base.neg_log_prior(z)[1], atol=1e-12)
    conf = (W > 0).astype(np.float64)
    fit = fit_to_joints(tiny_model, np.where(conf[..., None] > 0, X, np.nan), conf, missing="conditional_mean",
                        conditional_weights="features", conditional_neighbours=5, conditional_adaptive=True)
    assert np.isfinite(fit.joints).all()
    with pytest.raises(ValueError, match="conditional_weights"):
        fit_to_joints(tiny_model, X, missing="conditional", conditional_weights="joints")
    with pytest.raises(ValueError, match="conditional_bandwidth"):
        fit_to_joints(tiny_model, X, missing="conditional", conditional_bandwidth=0.0)


def test_yaw_rotation_is_rodrigues_about_the_axis():
    from skeleton.rotations import axis_angle_to_matrix

    g = torch.Generator().manual_seed(4)
    u = torch.randn(3, dtype=torch.float64, generator=g)
    u = u / u.norm()
    theta = torch.tensor([[-3.0, -0.4, 0.0], [1e-9, 2.0, 3.1]], dtype=torch.float64)
    U = axis_angle_to_matrix(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64))
    want = axis_angle_to_matrix(theta[..., None] * u) @ U
    torch.testing.assert_close(yaw_rotation(theta, u, U), want, rtol=0, atol=1e-12)


def test_yaw_fit_pairs_is_the_weighted_least_squares_yaw_and_translation():
    g = torch.Generator().manual_seed(5)
    u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    q = torch.randn(4, 27, 3, dtype=torch.float64, generator=g)
    w = torch.rand(4, 27, dtype=torch.float64, generator=g) * (torch.rand(4, 27, generator=g) > 0.3)
    R_true = yaw_rotation(torch.tensor([0.4, -2.0, 3.0, 1.2], dtype=torch.float64), u, torch.eye(3, dtype=torch.float64))
    a = q @ R_true.transpose(-1, -2) + torch.tensor([0.1, -0.3, 2.0], dtype=torch.float64)
    a = a + 0.05 * torch.randn(a.shape, dtype=torch.float64, generator=g)

    def cost(R, t):
        return (w * ((q @ R.transpose(-1, -2) + t[..., None, :] - a) ** 2).sum(-1)).sum(-1)

    R, t = yaw_fit_pairs(a, w, q, u)
    E, theta, _ = yaw_align_pairs(a, w, q, u)
    torch.testing.assert_close(cost(R, t), E)                              # the closed form's residual
    grid = torch.linspace(-math.pi, math.pi, 2001, dtype=torch.float64)
    for b in range(4):                                                     # no angle of a fine grid is better
        Rg = yaw_rotation(grid, u, torch.eye(3, dtype=torch.float64))
        W = w[b].sum()
        tg = (w[b] @ a[b]) / W - (Rg @ ((w[b] @ q[b]) / W)[:, None])[..., 0]
        cg = (w[b] * ((q[b] @ Rg.transpose(-1, -2) + tg[:, None] - a[b]) ** 2).sum(-1)).sum(-1)
        assert float(cost(R, t)[b]) <= float(cg.min()) + 1e-9
