"""The sequence protocol: windows, lasting occlusion segments, the acceleration error, an end-to-end run."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.dog import procedural_motions
from estimators.evaluate_sequence import (
    SequenceProtocol,
    _segments,
    acceleration_error,
    evaluate_sequence,
    format_sequence_table,
    sequence_methods,
    sequence_windows,
    simulate_sequence,
)
from estimators.simulate import LEGS, point_parts


def test_windows_are_consecutive_frames_at_the_protocol_rate():
    clips = procedural_motions(2, duration=3.0, fps=60.0, seed=0)
    proto = SequenceProtocol(fps=30.0, window_seconds=1.0, windows_per_clip=2)
    wins = sequence_windows(clips, proto)
    assert len(wins) == 4 and all(w.num_frames == 30 and w.fps == 30.0 for w in wins)
    full = clips[0].subsample(2).positions()
    first = wins[0].positions()
    assert np.allclose(first, full[:30])
    with pytest.raises(ValueError, match="resampled"):
        sequence_windows(procedural_motions(1, duration=2.0, fps=25.0), proto)


def test_occlusion_segments_last_and_cover_the_share():
    rng = np.random.default_rng(0)
    lengths, covered, T = [], [], 30 * 60
    for _ in range(20):
        segs = _segments(T, 30.0, 0.3, 1.5, 0.3, rng)
        m = np.zeros(T, bool)
        for a, b in segs:
            m[a:b] = True
            if b < T:
                lengths.append((b - a) / 30.0)
        covered.append(m.mean())
    assert 0.3 - 0.01 <= min(lengths) and max(lengths) <= 1.5 + 0.01
    assert 0.22 < np.mean(covered) < 0.38


def test_simulated_window_hides_whole_legs_in_segments():
    clip = procedural_motions(1, duration=4.0, fps=30.0, seed=1)[0]
    from estimators.dog import parts_for_skeleton

    sk = clip.skeleton
    pp = point_parts(parts_for_skeleton(sk), sk.names, sk.end_site_parents)
    truth = clip.positions(include_end_sites=True)
    sim = simulate_sequence(truth, pp, SequenceProtocol(dropout_fraction=0.1), seed=3)
    assert sim.info["segments"]
    for part, a, b in sim.info["segments"]:
        mask = np.ones(len(pp), bool) if part == "all" else (pp == part)
        assert part == "all" or part in LEGS
        assert np.isnan(sim.joints[a:b][:, mask]).all()
    assert np.isfinite(sim.joints[~sim.occluded]).all()
    assert (sim.confidence[sim.occluded] == 0).all()


def test_acceleration_error():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(10, 4, 3))
    assert acceleration_error(g, g) == 0.0
    lin = g + np.arange(10)[:, None, None] * 0.01  # a constant velocity adds no acceleration
    assert acceleration_error(lin, g) == pytest.approx(0.0, abs=1e-9)
    bump = g.copy()
    bump[5, 0, 0] += 0.001  # 1 mm at one point of one frame: second differences -1, 2, -1 mm
    assert acceleration_error(bump, g) == pytest.approx(1000 * 0.004 / (8 * 4), rel=1e-6)


def test_end_to_end_on_procedural_clips(tiny_model):
    clips = procedural_motions(1, duration=2.0, fps=30.0, seed=5)
    proto = SequenceProtocol(window_seconds=1.0, windows_per_clip=1)
    meths = sequence_methods(tiny_model, ["raw", "hgplvm", "hgplvm_smooth", "nn"],
                             fit_options={"starts": 2, "hypotheses": 1, "fine_iter": 3, "smooth_iter": 5})
    res = evaluate_sequence(meths, clips, protocol=proto, seeds=[0])
    m = res["methods"]
    assert m["raw"]["accel_error"] is None and m["hgplvm"]["accel_error"] > 0
    for name in ("hgplvm", "hgplvm_smooth", "nn"):
        assert m[name]["mpjpe"] > 0 and m[name]["fps"] > 0
    assert "accel" in format_sequence_table(res)


def test_encoder_methods_of_the_sequence_protocol(tiny_model):
    meths = {m.name: m for m in sequence_methods(tiny_model, ["encoder", "encoder_refine", "hgplvm_whole_encoder"],
                                                 sequence_options={"iters": 50})}
    assert meths["encoder"].options == {"init": "encoder", "refine": 0}
    assert meths["encoder_refine"].options["init"] == "encoder" and meths["encoder_refine"].options["refine"] > 0
    so = meths["hgplvm_whole_encoder"].options["sequence_options"]
    assert so["start"] == "encoder" and so["dynamics_weight"] == 0.0 and so["iters"] == 50 and so["fps"] == 30.0
    with pytest.raises(ValueError, match="hgplvm_whole_encoder"):
        sequence_methods(tiny_model, ["encoders"])
    from estimators.temporal_filter import DEFAULT_SIGMA, FOOTAGE_OPTIONS

    f = {m.name: m for m in sequence_methods(tiny_model, ["encoder_filter", "window_encoder_filter",
                                                          "encoder_complete_filter", "encoder_points"])}
    assert f["encoder_filter"].options == {"init": "encoder", "refine": 0, "temporal_filter": DEFAULT_SIGMA}
    assert f["encoder_points"].options == {**FOOTAGE_OPTIONS, "init": "encoder", "refine": 0}
    assert FOOTAGE_OPTIONS["point_refine"] > 0 and "points network" in f["encoder_points"].description
    old = {k: v for k, v in FOOTAGE_OPTIONS.items() if k != "point_refine"}  # session 11's path
    assert f["encoder_complete_filter"].options == {**old, "init": "encoder", "refine": 0}
    assert f["window_encoder_filter"].options["init"] == "window_encoder"
    wide = sequence_methods(tiny_model, ["encoder_filter"], fit_options={"temporal_filter": 3.0})[0]
    assert wide.options["temporal_filter"] == 3.0 and "3 frames" in wide.description
