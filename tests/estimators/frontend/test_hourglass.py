"""Stacked hourglass: shapes, parameter count, integral decoding, learning on a fixed batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.frontend.hourglass import (
    HourglassConfig,
    StackedHourglass,
    decode_outputs,
    hourglass_loss,
)

TINY = HourglassConfig(num_joints=5, num_stacks=2, depth=2, width=16)


def test_shapes_and_intermediate_outputs():
    torch.manual_seed(0)
    net = StackedHourglass(TINY)
    out = net(torch.rand(2, 4, 256, 256))
    assert len(out) == 2 and all(o.shape == (2, 10, 64, 64) for o in out)
    with pytest.raises(ValueError, match="input must have shape"):
        net(torch.rand(2, 3, 256, 256))
    with pytest.raises(ValueError, match="divisible"):
        HourglassConfig(input_size=200)
    with pytest.raises(ValueError, match="positive integer"):
        HourglassConfig(num_stacks=0)


def test_full_size_parameter_count_matches_newell_two_stacks():
    # Newell et al. / Wei Yang's 2-stack hourglass for 43 joints has about 6.6 M parameters
    n = StackedHourglass(HourglassConfig(num_joints=43)).num_parameters()
    assert 6.3e6 < n < 6.9e6


def test_integral_decoding_of_a_known_peak():
    j, h = 3, 64
    out = torch.full((1, 2 * j, h, h), -30.0)
    peaks = [(10, 20), (33, 5), (63, 63)]  # (row, col) in heatmap pixels
    for k, (r, c) in enumerate(peaks):
        out[0, k, r, c] = 30.0
        out[0, j + k] = 0.25 * k - 0.2  # constant depth maps
    dec = decode_outputs(out)
    for k, (r, c) in enumerate(peaks):
        assert torch.allclose(dec.joints[0, k, :2], torch.tensor([4.0 * c + 1.5, 4.0 * r + 1.5]), atol=1e-4)
        assert torch.isclose(dec.joints[0, k, 2], torch.tensor(255 * (0.25 * k - 0.2 + 0.5)), atol=1e-3)
    assert torch.allclose(dec.confidence, torch.ones(1, j), atol=1e-5)
    flat = decode_outputs(torch.zeros(1, 2, h, h))
    assert flat.confidence.item() < 0.01  # a flat heatmap is no confidence
    assert torch.allclose(flat.joints[0, 0, :2], torch.tensor([127.5, 127.5]))


def test_depth_skip_puts_an_untrained_network_on_the_observed_surface():
    torch.manual_seed(0)
    net = StackedHourglass(HourglassConfig(num_joints=3, num_stacks=2, depth=2, width=16)).eval()
    x = torch.zeros(2, 4, 256, 256)
    x[:, :3, 100:140, 80:160] = 0.5
    x[0, 3, 100:140, 80:160] = 0.5  # a flat dog at half the root range (4 m)
    x[1, 3, 100:140, 80:160] = 0.25  # and at 2 m
    with torch.no_grad():
        for out in net(x):
            dec = net.decode(out)
            assert torch.allclose(dec.joints[0, :, 2], torch.tensor([127.5, 127.5, 127.5]), atol=1e-4)
            assert torch.allclose(dec.joints[1, 0, 2], torch.tensor(63.75), atol=1e-4)
            assert torch.allclose(dec.joints[1, 1:, 2], torch.tensor(127.5), atol=1e-4)  # offsets 0
    plain = StackedHourglass(HourglassConfig(num_joints=3, num_stacks=1, depth=2, width=16, depth_skip=False)).eval()
    with torch.no_grad():
        assert torch.allclose(plain.decode(plain(x)[-1]).joints[..., 2], torch.tensor(127.5), atol=1e-4)


def test_absolute_depth_decoding_gives_root_relative_offsets():
    out = torch.zeros(1, 4, 8, 8)
    out[0, 2] = 0.5 - 0.5  # root at 127.5 (4 m in root units)
    out[0, 3] = 0.55 - 0.5  # joint 1 at 0.55 * 255 root units: 0.05 * 8 m = 0.4 m behind the root
    dec = decode_outputs(out, absolute_depth=True, root=0, depth_ratio=2.0)
    assert torch.isclose(dec.joints[0, 0, 2], torch.tensor(127.5))
    assert torch.isclose(dec.joints[0, 1, 2], torch.tensor(2.0 * 0.05 * 255 + 127.5), atol=1e-4)


def test_a_few_steps_lower_the_loss_on_a_fixed_batch():
    torch.manual_seed(1)
    net = StackedHourglass(HourglassConfig(num_joints=4, num_stacks=1, depth=2, width=16))
    x = torch.rand(2, 4, 256, 256)
    y = torch.rand(2, 4, 3) * 200 + 28
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = hourglass_loss(net(x), y)
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert np.mean(losses[-3:]) < 0.8 * losses[0]
    with pytest.raises(ValueError, match="target"):
        hourglass_loss(net(x), y[..., :2])


def test_decode_rejects_odd_channels():
    with pytest.raises(ValueError):
        decode_outputs(torch.zeros(1, 3, 8, 8))
    assert np.isfinite(decode_outputs(torch.randn(2, 4, 8, 8)).joints.numpy()).all()
