"""hgplvm.optim.batched_lbfgs: independent problems solved in one batch."""

from __future__ import annotations

import torch

from hgplvm.optim import batched_lbfgs


def test_batched_lbfgs_solves_independent_problems():
    g = torch.Generator().manual_seed(0)
    B, n = 16, 5
    M = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    A = M @ M.transpose(-1, -2) + 0.1 * torch.eye(n, dtype=torch.float64)
    c = torch.randn(B, n, generator=g, dtype=torch.float64)

    def quad(x, rows):
        d = x - c[rows]
        return 0.5 * torch.einsum("bi,bij,bj->b", d, A[rows], d)

    x, f, stats = batched_lbfgs(quad, torch.zeros(B, n, dtype=torch.float64), max_iter=200, tol=1e-12)
    assert torch.allclose(x, c, atol=1e-5)
    # Rosenbrock rows with different scales: every row reaches the minimum (1, 1)
    s = torch.linspace(1.0, 100.0, 8, dtype=torch.float64)

    def rosen(x, rows):
        return (1 - x[:, 0]) ** 2 + s[rows] * (x[:, 1] - x[:, 0] ** 2) ** 2

    x, f, stats = batched_lbfgs(rosen, torch.full((8, 2), -1.0, dtype=torch.float64), max_iter=300, tol=1e-14)
    assert torch.allclose(x, torch.ones(8, 2, dtype=torch.float64), atol=1e-4)
    assert stats["iterations"] <= 300 and stats["evaluations"] > 0


def test_batched_lbfgs_objective_in_another_dtype_and_wrong_shape():
    """A float64 objective of float32 rows is optimised in float32; one value per row is required."""
    import pytest

    c = torch.arange(6, dtype=torch.float64).reshape(3, 2)

    def quad64(x, rows):
        return ((x.double() - c[rows]) ** 2).sum(-1)

    x, f, _ = batched_lbfgs(quad64, torch.zeros(3, 2, dtype=torch.float32), max_iter=50, tol=1e-10)
    assert x.dtype == torch.float32 and f.dtype == torch.float32
    assert torch.allclose(x.double(), c, atol=1e-4)
    with pytest.raises(ValueError, match="one value per row"):
        batched_lbfgs(lambda x, rows: (x ** 2).sum(), torch.zeros(3, 2, dtype=torch.float64), max_iter=5)
