"""Weights W1 * W2 * confidence, the metrics, and the simulated network output."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.metrics import (
    bone_length_error,
    mpjpe,
    pa_mpjpe,
    pck,
    procrustes_align,
    score_frames,
)
from estimators.simulate import (
    LEGS,
    NOISE_PRESETS,
    NoiseModel,
    point_parts,
    simulate_network,
    with_overrides,
)
from estimators.weights import bone_weights, fitting_weights, joint_weights
from skeleton import dogs


@pytest.fixture(scope="module")
def sk():
    return dogs.mann_skeleton()


@pytest.fixture(scope="module")
def rest(sk):
    return sk.rest_positions(include_end_sites=True)[None]  # (1, 27, 3)


def test_w1_is_the_dog_definition(sk):
    w = joint_weights(sk, sk.num_joints)
    assert np.allclose(w, dogs.mann_w1())
    assert w[sk.index("Hips")] == 5 and w[sk.index("LeftArm")] == 0.5 and w[sk.index("LeftUpLeg")] == 0.8
    w27 = joint_weights(sk, sk.num_joints + sk.num_end_sites)
    assert w27.shape == (27,) and np.all(w27[21:] == 1)
    assert np.allclose(joint_weights(dogs.rgbd_dog_skeleton(), 43), dogs.rgbd_dog_w1())
    with pytest.raises(ValueError, match="points"):
        joint_weights(sk, 22)


def test_w2_literal_rule_and_alternatives(sk, rest):
    X = rest.copy()
    j = sk.index("LeftForeArm")
    p = sk.parents[j]
    d = X[0, j] - X[0, p]
    L = np.linalg.norm(d)
    for factor, literal, linear in ((1.5, 1.0, 0.5), (3.0, 0.5, 0.0), (5.0, 0.25, 0.0)):
        Y = rest.copy()
        Y[0, j:] += 0.0  # keep the rest
        Y[0, j] = X[0, p] + factor * d  # this bone alone scaled (its children's bones change too)
        w = bone_weights(Y, sk)
        assert w[0, j] == pytest.approx(literal)  # deviation factor - 1, weight min(1, 1/dev)
        assert bone_weights(Y, sk, rule="linear")[0, j] == pytest.approx(linear)
        assert 0 < bone_weights(Y, sk, rule="gaussian", scale=1.0)[0, j] <= 1
        assert bone_weights(Y, sk, rule="none")[0, j] == 1
        assert bone_weights(Y, sk, rule=lambda dev: np.exp(-dev))[0, j] == pytest.approx(np.exp(-(factor - 1)))
    assert L > 0
    # exact skeleton: all ones; the zero-length Spine bone and the root keep 1
    assert np.all(bone_weights(rest, sk) == 1)
    with pytest.raises(ValueError, match="unknown W2 rule"):
        bone_weights(rest, sk, rule="inverse")


def test_weights_zero_where_missing_and_times_confidence(sk, rest):
    X = np.repeat(rest, 3, axis=0)
    X[1, 4] = np.nan
    C = np.ones(X.shape[:2])
    C[2, 7] = 0.25
    W = fitting_weights(X, sk, C)
    assert W[1, 4] == 0 and np.isfinite(W).all()
    assert W[2, 7] == pytest.approx(0.25 * joint_weights(sk, 27)[7])
    assert W[1, 5] == joint_weights(sk, 27)[5]  # a missing parent leaves the child's bone unmeasured (1)


def test_metrics_known_values(sk, rest):
    G = np.repeat(rest, 2, axis=0)
    P = G + np.array([0.01, 0.0, 0.0])
    assert mpjpe(P, G) == pytest.approx(10.0)
    assert pck(P, G, 5.0) == 0.0 and pck(P, G, 10.5) == 1.0
    # PA-MPJPE ignores a similarity transform
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    S = 1.3 * G @ R.T + 2.0
    assert pa_mpjpe(S, G) == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(procrustes_align(S, G), G, atol=1e-12)
    assert bone_length_error(G, sk) == pytest.approx(0.0, abs=1e-9)
    assert bone_length_error(1.1 * G, sk) > 0
    mask = np.zeros(G.shape[:2], dtype=bool)
    assert np.isnan(mpjpe(P, G, mask))
    pp = point_parts(dogs.MANN_PARTS, sk.names, sk.end_site_parents)
    occ = np.zeros(G.shape[:2], dtype=bool)
    occ[0, pp == "tail"] = True
    s = score_frames(P, G, visible=~occ, occluded=occ, parts=pp, skeleton=sk)
    assert s["mpjpe"] == pytest.approx(10.0) and s["mpjpe_occluded"] == pytest.approx(10.0)
    assert set(s["parts"]) == set(dogs.MANN_PARTS)
    raw = score_frames(P, G, visible=~occ, occluded=occ, parts=pp, skeleton=sk, pred_valid=~occ)
    assert raw["mpjpe"] is None and raw["mpjpe_visible"] == pytest.approx(10.0)
    with pytest.raises(ValueError, match="must both be"):
        mpjpe(P[:, :3], G)


def test_point_parts_give_end_sites_their_parents_part(sk):
    pp = point_parts(dogs.MANN_PARTS, sk.names, sk.end_site_parents)
    assert len(pp) == 27
    for e, j in enumerate(sk.end_site_parents):
        assert pp[21 + e] == pp[j]


def test_simulation_follows_the_protocol(sk):
    rng = np.random.default_rng(0)
    T = 400
    G = sk.rest_positions(include_end_sites=True)[None] + rng.normal(scale=0.01, size=(T, 27, 3))
    pp = point_parts(dogs.MANN_PARTS, sk.names, sk.end_site_parents)
    a = simulate_network(G, pp, "default", seed=5)
    b = simulate_network(G, pp, "default", seed=5)
    assert np.array_equal(a.joints, b.joints, equal_nan=True)
    # the rigid transform is a rotation about the vertical plus a translation of at most 2 m
    assert np.allclose(a.rotation[1], [0, 1, 0]) and np.allclose(a.rotation @ a.rotation.T, np.eye(3))
    assert np.linalg.norm(a.translation) <= 2.0
    assert np.allclose(a.truth, G @ a.rotation.T + a.translation)
    # occlusion: whole legs, about 30 % of frames, NaN with confidence 0
    occ_frames = a.occluded.any(1)
    assert 0.2 < occ_frames.mean() < 0.4
    for t in np.flatnonzero(occ_frames):
        parts = set(pp[a.occluded[t]])
        assert len(parts) == 1 and parts <= set(LEGS) and a.occluded[t, pp == next(iter(parts))].all()
    assert np.isnan(a.joints[a.occluded]).all() and (a.confidence[a.occluded] == 0).all()
    # noise: sigma 20 mm on x, y and 40 mm on z, outliers about 5 % at 100-300 mm
    e = (a.joints - a.truth)[~a.occluded & ~a.outlier]
    assert np.std(e[:, 0]) == pytest.approx(0.02, rel=0.1) and np.std(e[:, 2]) == pytest.approx(0.04, rel=0.1)
    assert 0.03 < a.outlier.mean() < 0.07
    d = np.linalg.norm((a.joints - a.truth)[a.outlier], axis=-1)
    assert d.min() > 0.02 and d.max() < 0.45 and 0.15 < np.median(d) < 0.25
    clean = simulate_network(G, pp, "clean", seed=1)
    assert np.allclose(clean.joints, clean.truth)
    two = simulate_network(G, pp, "two_limbs", seed=1)
    assert max(len(set(pp[two.occluded[t]])) for t in range(T)) == 2
    th = simulate_network(G, pp, "tail_and_head", seed=1)
    assert set(pp[th.occluded.any(0)]) == {"tail", "head"}
    assert set(NOISE_PRESETS) >= {"default", "clean", "heavy_tails", "two_limbs", "tail_and_head"}
    with pytest.raises(ValueError, match="probability"):
        NoiseModel(outlier_rate=1.5)
    with pytest.raises(ValueError, match="unknown noise setting"):
        simulate_network(G, pp, "loud")
    assert with_overrides(NOISE_PRESETS["default"], sigma_z=0.0).sigma_z == 0.0
