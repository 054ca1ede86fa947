"""The temporal particle conditional of hidden columns (hgplvm.temporal)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hgplvm.temporal import TemporalConditional


def _phase_sequences(n: int = 3, T: int = 120, seed: int = 0) -> list[np.ndarray]:
    """Columns (cos p, sin p) of a phase p advancing ~0.2 rad per frame, at random starts: the visible
    column cos p says sin p only up to its sign; its change over a few frames says the sign."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = rng.uniform(0, 2 * math.pi) + 0.2 * np.arange(T) * rng.uniform(0.9, 1.1)
        out.append(np.c_[np.cos(p), np.sin(p)])
    return out


def test_output_shapes_and_rows():
    seqs = [np.random.default_rng(i).normal(size=(30 + i, 4)) for i in range(3)]
    tc = TemporalConditional(seqs, offsets=(-2, 0, 2), neighbours=5)
    assert tc.num_particles == sum(s.shape[0] for s in seqs)
    Y = np.random.default_rng(9).normal(size=(12, 4))
    obs = np.ones(Y.shape, dtype=bool)
    obs[3:8, 2:4] = False
    Y[3:8, 2:4] = np.nan  # ignored where not observed
    mu, var = tc.predict(Y, obs, [2, 3])
    assert mu.shape == (12, 2) and var.shape == (12, 2)
    assert torch.isfinite(mu).all() and (var >= 0).all()
    mu_r, var_r = tc.predict(Y, obs, slice(2, 4), rows=[3, 5])
    assert torch.allclose(mu_r, mu[[3, 5]]) and torch.allclose(var_r, var[[3, 5]])
    d2, informed = tc.distances(Y, obs)
    assert d2.shape == (12, tc.num_particles) and informed.all()
    strided = TemporalConditional(seqs, offsets=(-2, 0, 2), stride=4)
    assert strided.num_particles == sum(-(-s.shape[0] // 4) for s in seqs)


def test_no_comparison_crosses_a_sequence_boundary():
    # two sequences; the query is the end of A followed by the start of B: an exact match of the
    # concatenated rows, which must not exist as a particle window
    A = np.c_[np.arange(10.0), np.zeros(10)]
    B = np.c_[100 + np.arange(10.0), np.ones(10)]
    tc = TemporalConditional([A, B], offsets=(0, 1), neighbours=3, scale=np.ones(2))
    Y = np.stack([A[-1], B[0]])
    obs = np.ones(Y.shape, dtype=bool)
    d2, _ = tc.distances(Y, obs)
    last_of_a = int(((tc.sequence_of == 0) & (tc.frame_of == 9)).nonzero()[0])
    assert math.isinf(float(d2[0, last_of_a]))  # its frame + 1 would be B's first frame
    assert torch.isfinite(d2[1]).all()  # the query's own last frame: offset 1 leaves the query, not used
    # every particle whose window fits is finite: exactly those not at a sequence's last frame
    fits = ~(tc.frame_of == 9)
    assert torch.equal(torch.isfinite(d2[0]), fits)


def test_the_window_says_what_one_frame_cannot():
    train = _phase_sequences(4, seed=0)
    test = _phase_sequences(2, seed=1)
    frame = TemporalConditional(train, offsets=(0,), neighbours=10)
    window = TemporalConditional(train, offsets=(-3, 0, 3), neighbours=10)
    err = {"frame": [], "window": []}
    for Y in test:
        obs = np.ones(Y.shape, dtype=bool)
        obs[:, 1] = False  # sin p hidden in every frame; cos p seen
        rows = np.arange(3, Y.shape[0] - 3)
        for name, tc in (("frame", frame), ("window", window)):
            mu, _ = tc.predict(Y, obs, [1], rows=rows)
            err[name].append(np.abs(mu[:, 0].numpy() - Y[rows, 1]))
    e_frame, e_window = np.concatenate(err["frame"]).mean(), np.concatenate(err["window"]).mean()
    assert e_frame > 0.3  # one frame: the sign of sin p is a coin toss
    assert e_window < 0.25 * e_frame


def test_bridge_pins_the_gap_to_what_is_seen_at_its_ends():
    train = _phase_sequences(4, seed=0)
    Y = _phase_sequences(1, seed=2)[0].copy()
    Y[:, 1] += 0.3  # the hidden column shifted from anything in training
    obs = np.ones(Y.shape, dtype=bool)
    obs[40:60, 1] = False
    tc = TemporalConditional(train, offsets=(-3, 0, 3), neighbours=10)
    rows = np.arange(40, 60)
    plain, _ = tc.predict(Y, obs, [1], rows=rows, target_weight=0.0)
    pinned, _ = tc.predict(Y, obs, [1], rows=rows, target_weight=0.0, bridge=True)
    e_plain = np.abs(plain[:, 0].numpy() - Y[rows, 1]).mean()
    e_pinned = np.abs(pinned[:, 0].numpy() - Y[rows, 1]).mean()
    assert e_plain > 0.2 and e_pinned < 0.5 * e_plain


def test_nothing_observed_in_the_window_gives_the_prior():
    train = _phase_sequences(2, seed=0)
    tc = TemporalConditional(train, offsets=(-1, 0, 1))
    Y = np.full((8, 2), np.nan)
    obs = np.zeros(Y.shape, dtype=bool)  # a leaf hidden everywhere and nothing else seen: handled
    mu, var = tc.predict(Y, obs, [1], bridge=True)
    allrows = np.concatenate(train)[:, 1]
    assert torch.allclose(mu[:, 0], torch.full((8,), allrows.mean(), dtype=torch.float64))
    assert torch.allclose(var[:, 0], torch.full((8,), allrows.var(), dtype=torch.float64))


def test_bad_input_is_named():
    train = _phase_sequences(2, seed=0)
    tc = TemporalConditional(train, offsets=(-1, 0, 1))
    Y = train[0][:10].copy()
    obs = np.ones(Y.shape, dtype=bool)
    Y[4, 0] = np.nan
    with pytest.raises(ValueError, match="frame 4, column 0"):
        tc.predict(Y, obs, [1])
    with pytest.raises(ValueError, match="boolean mask"):
        tc.predict(train[0][:10], obs.astype(int), [1])
    with pytest.raises(ValueError, match="target"):
        tc.predict(train[0][:10], obs, [5])
    with pytest.raises(ValueError, match=r"Y must be \(T, 2\)"):
        tc.predict(np.zeros((4, 3)), np.ones((4, 3), bool), [1])
    with pytest.raises(ValueError, match="rows"):
        tc.predict(train[0][:10], obs, [1], rows=[10])
    bad = [train[0].copy()]
    bad[0][7, 1] = np.inf
    with pytest.raises(ValueError, match="sequence 0 has a non-finite value at row 7, column 1"):
        TemporalConditional(bad)
    with pytest.raises(ValueError, match="at least one"):
        TemporalConditional([])
    with pytest.raises(ValueError, match="columns"):
        TemporalConditional([np.zeros((5, 2)), np.zeros((5, 3))])
    with pytest.raises(ValueError, match="offsets"):
        TemporalConditional(train, offsets=(0, 0))
    with pytest.raises(ValueError, match="neighbours"):
        TemporalConditional(train, neighbours=0)
    with pytest.raises(ValueError, match="bandwidth"):
        TemporalConditional(train, bandwidth=float("nan"))


def test_distances_match_a_direct_sum():
    rng = np.random.default_rng(0)
    seqs = [rng.normal(size=(n, 3)) for n in (7, 9)]
    offs = (-2, 0, 1)
    tc = TemporalConditional(seqs, offsets=offs, offset_weights=(0.5, 1.0, 2.0), scale=np.ones(3))
    Y = rng.normal(size=(5, 3))
    m = rng.random((5, 3)) > 0.3
    d2, _ = tc.distances(Y, m)
    P = np.concatenate(seqs)
    frame = np.r_[np.arange(7), np.arange(9)]
    length = np.r_[np.full(7, 7), np.full(9, 9)]
    want = np.zeros((5, 16))
    for t in range(5):
        for n in range(16):
            for o, om in zip(offs, (0.5, 1.0, 2.0), strict=True):
                if not 0 <= t + o < 5:
                    continue
                if not 0 <= frame[n] + o < length[n]:
                    want[t, n] = np.inf
                    break
                want[t, n] += om * (m[t + o] * (Y[t + o] - P[n + o]) ** 2).sum()
    assert np.allclose(d2.numpy(), want)
