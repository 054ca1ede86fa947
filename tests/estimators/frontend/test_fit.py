"""The end-to-end path through a fitting stage: renders -> frontend -> PriorFit (fit_to_joints) -> scores."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.fitting import fit_to_joints
from estimators.frontend.evaluate import evaluate_frontends, score_joints, synthetic_truth
from estimators.frontend.fit import PriorFit, model_point_names, segments_of
from estimators.frontend.protocol import ConstantFrontend, NoisyOracleFrontend, mann_limbs
from estimators.frontend.render import mann_body
from estimators.frontend.synthetic import PosePool, SyntheticRGBD


@pytest.fixture(scope="module")
def gait_renders(gait_clips, tiny_model):
    """Every 3rd frame of the two held-out gait clips (5 frames each) as a pose pool with clip labels."""
    sk = tiny_model.skeleton
    clips = [m.subsample(3) for m in gait_clips[4:]]
    pos = np.concatenate([m.positions(include_end_sites=True)[:5] for m in clips])
    labels = tuple(f"clip{k}" for k in range(len(clips)) for _ in range(5))
    ends = np.asarray(sk.end_site_parents)
    parents = np.concatenate([np.asarray(sk.parents), ends])
    pool = PosePool(pos, model_point_names(tiny_model), parents, mann_body(sk.names, sk.parents, ends), labels,
                    np.tile(np.arange(5) * 3, len(clips)))
    return SyntheticRGBD(pool)


def test_segments_and_point_names(tiny_model):
    assert [s.tolist() for s in segments_of(["a", "a", "b", "a"])] == [[0, 1], [2], [3]]
    assert segments_of([]) == []
    names = model_point_names(tiny_model)
    assert len(names) == 27 and names[21] == "HeadSite"
    with pytest.raises(ValueError, match="first difference at point 1"):
        PriorFit(tiny_model, names=(names[0], names[2], *names[2:]))
    with pytest.raises(ValueError, match="unknown fit options"):
        PriorFit(tiny_model, sigmaa=0.1)


def test_weights_threshold_relative_and_missing(tiny_model):
    f = PriorFit(tiny_model, min_confidence=0.2, relative=True)
    j = np.zeros((2, 27, 3))
    j[1, 3] = np.nan
    c = np.full((2, 27), 0.5)
    c[0, :3] = 0.1
    c[0, 3] = 1.0
    w = f.weights(j, c)
    assert np.all(w[0, :3] == 0) and w[1, 3] == 0  # below the threshold, missing
    assert np.isclose(w[0][w[0] > 0].mean(), 1.0) and np.isclose(w[1][w[1] > 0].mean(), 1.0)
    assert np.isclose(w[0, 3] / w[0, 4], 2.0)  # the ratios of confidences survive
    assert np.all(PriorFit(tiny_model, power=0.0).weights(j, c)[0] == 1.0)


def test_end_to_end_through_the_prior_fit(gait_renders, tiny_model):
    data = gait_renders
    idx = np.arange(data.pool.num_frames)
    truth = synthetic_truth(data, idx, seed=2, batch_size=4)
    names = data.label_names
    oracle = NoisyOracleFrontend(truth, mann_limbs(names), names, sigma_xy=0.03, sigma_z=0.05,
                                 outlier_rate=0.0, occlusion_rate=0.3, seed=1)
    fit = PriorFit(tiny_model, segments=data.pool.clip, names=names, rotation="full", sigma=(0.03, 0.03, 0.05))
    res = evaluate_frontends({"oracle": oracle, "constant": ConstantFrontend(np.full((27, 3), 128.0), names)},
                             data, idx, seed=2, batch_size=4, fit={"oracle": fit})
    ev = res["oracle"]
    assert res["constant"].fitted is None  # not named in the mapping: not fitted
    assert np.allclose(ev.truth, truth)
    # one fit per clip, each a sequence of its own frames
    assert len(fit.results) == 2 and not fit.failed and all(r.num_frames == 5 for r in fit.results)
    direct = fit_to_joints(tiny_model, ev.joints[5:], np.where(np.isnan(ev.joints[5:, :, 0]), 0.0, ev.confidence[5:]),
                           rotation="full", sigma=(0.03, 0.03, 0.05), sequence=True)
    assert np.allclose(ev.fitted[5:], direct.joints, atol=1e-6)
    # the fit scores as its own output and fills the occluded limb
    assert np.isfinite(ev.fitted).all() and ev.fitted_scores.missing_fraction == 0
    assert np.isclose(ev.fitted_scores.mpjpe_mm, score_joints(ev.fitted, truth).mpjpe_mm)
    # a valid pose of the model's skeleton: bone lengths kept
    sk = tiny_model.skeleton
    bones = np.linalg.norm(ev.fitted[:, 1:21] - ev.fitted[:, sk.parents[1:]], axis=-1)
    assert np.allclose(bones, np.linalg.norm(sk.offsets[1:], axis=-1), atol=1e-6)
    # on these clean gaits the prior pulls the noisy joints towards the truth
    assert ev.fitted_scores.mpjpe_mm < ev.scores.mpjpe_mm
    with pytest.raises(ValueError, match="unknown frontends"):
        evaluate_frontends({"oracle": oracle}, data, idx[:2], seed=2, fit={"other": fit})


def test_unfittable_clip_is_missing_not_copied(tiny_model):
    j = np.random.default_rng(0).normal(size=(3, 27, 3))
    c = np.ones((3, 27))
    c[2:] = 0.0  # the second clip has no confident joint
    fit = PriorFit(tiny_model, segments=["a", "a", "b"], rotation="full", fine_iter=2, starts=1, hypotheses=1)
    out = fit(j, c)
    assert fit.failed == [1] and np.isnan(out[2]).all() and np.isfinite(out[:2]).all()
