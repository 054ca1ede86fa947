"""Bad input to the library API gets a clear ValueError naming what is wrong (issue #19), and degenerate
training data give a model that trains, saves and loads."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from hgplvm import HGPLVM, SpecError, TrainingWarning, TreeSpec
from hgplvm.optim import batched_lbfgs

from .helpers import toy_data, toy_tree


@pytest.fixture(scope="module")
def model():
    m = HGPLVM(toy_tree(), toy_data(30))
    m.fit(max_iter=3)
    return m


# ---------------------------------------------------------------------------------------------- degenerate data
def test_a_part_that_never_moves_is_modelled_as_constant_and_reloads(tmp_path):
    Y = toy_data(30)
    Y[:, :3] = 1234.5  # the "upper" leaf is frozen (a large value: its centred columns are rounding noise)
    with pytest.warns(TrainingWarning, match="never move"):
        m = HGPLVM(toy_tree(), Y)
    assert m.constant_columns == (0, 1, 2)
    assert torch.equal(m.Yn[:, :3], torch.zeros(30, 3, dtype=torch.float64))
    assert all(torch.isfinite(p).all() for p in m.parameters())
    m.fit(max_iter=5)
    m.save(tmp_path / "m.safetensors")
    back = HGPLVM.load(tmp_path / "m.safetensors")
    dec = back.decode(back.nodes["root"].X[:4])
    assert torch.allclose(dec.mean[:, :3], torch.full((4, 3), 1234.5, dtype=torch.float64))
    assert math.isfinite(float(back.log_joint().detach()))


@pytest.mark.parametrize("factor, message", [(1e-300, "rescale"), (1e200, "rescale")])
def test_data_at_an_absurd_scale_is_refused_before_training(factor, message):
    with pytest.raises(ValueError, match=message):
        HGPLVM(toy_tree(), toy_data(30) * factor)


def test_data_at_a_tiny_but_representable_scale_trains_and_reloads(tmp_path):
    Y = toy_data(30)
    m = HGPLVM(toy_tree(), Y * 1e-100)
    m.fit(max_iter=3)
    m.save(tmp_path / "m.safetensors")
    back = HGPLVM.load(tmp_path / "m.safetensors")
    assert torch.isfinite(back.decode(torch.zeros(1, 2)).mean).all()


def test_all_constant_data_is_refused():
    with pytest.raises(ValueError, match="does not vary"):
        HGPLVM(toy_tree(), np.ones((30, 7)))


# ---------------------------------------------------------------------------------------------- model inputs
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"Y": toy_data(30).astype(complex)}, "real numbers"),
        ({"Y": toy_data(30) > 0}, "real numbers"),
        ({"Y": torch.ones(30, 7, dtype=torch.complex128)}, "real numbers"),
        ({"sequences": np.r_[np.nan, np.zeros(29)]}, "integer ids"),
        ({"sequences": np.r_[0.5, np.zeros(29)]}, "integer ids"),
        ({"lengthscale_floor": -1.0}, "lengthscale_floor"),
        ({"noise_floor": 0.0}, "noise_floor"),
        ({"noise_floor": float("nan")}, "noise_floor"),
        ({"lengthscale_prior": {"type": "gamma", "concentration": 2.0}}, "lengthscale_prior"),
        ({"scaling": "both"}, "scaling"),
        ({"standardise_latents": "yes"}, "standardise_latents"),
    ],
)
def test_bad_model_inputs_are_refused(kwargs, message):
    Y = kwargs.pop("Y", toy_data(30))
    with pytest.raises(ValueError, match=message):
        HGPLVM(toy_tree(), Y, **kwargs)


def test_time_stamps_far_apart_do_not_overflow():
    spec = {**toy_tree().to_dict(), "root_prior": "gp_time"}
    m = HGPLVM(spec, toy_data(30), times=np.arange(30) * 1e300)
    assert math.isfinite(float(m.log_joint()))
    with pytest.raises(ValueError, match="overflow"):
        HGPLVM(spec, toy_data(30), times=np.r_[-1e308, np.zeros(28), 1e308])


@pytest.mark.parametrize(
    "kwargs, message",
    [({"lr": 0}, "lr"), ({"lr": float("nan")}, "lr"), ({"history_size": 0}, "history_size"),
     ({"max_iter": -1}, "max_iter"), ({"max_iter": 2.5}, "max_iter"), ({"patience": 0}, "patience"),
     ({"tol": float("nan")}, "tol"), ({"max_time": -1}, "max_time")],
)
def test_bad_training_arguments_are_refused(model, kwargs, message):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match=message):
        model.fit(**kwargs)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_nan_or_empty_latents_are_refused_everywhere(model):
    nan = torch.full((1, 2), math.nan, dtype=torch.float64)
    ok = torch.zeros(1, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="NaN"):
        model.children_means("root", nan)
    with pytest.raises(ValueError, match="'upper' contains NaN"):
        model.decode_latents({"upper": nan, "lower": ok})
    with pytest.raises(ValueError, match="'lower' contains NaN"):
        model.latent_log_prior({"root": ok, "upper": ok, "lower": nan})
    with pytest.raises(ValueError, match="needs a latent for node 'lower'"):
        model.latent_log_prior({"root": ok, "upper": ok})
    with pytest.raises(ValueError, match="empty batch"):
        model.decode(torch.zeros(0, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="leaf"):
        model.children_means("upper", ok)
    with pytest.raises(ValueError, match="batch shape"):
        model.decode_latents({"upper": ok, "lower": torch.zeros(2, 2, dtype=torch.float64)})
    # the good path keeps its shapes
    assert model.latent_log_prior({"root": ok[0], "upper": ok[0], "lower": ok[0]}).shape == ()


def test_bad_projection_input_is_refused(model):
    Y = toy_data(30)[:2]
    with pytest.raises(ValueError, match="mask must be"):
        model.project(Y, np.ones(5, dtype=bool))
    with pytest.raises(ValueError, match="training scales"):
        model.project(Y * 1e300)
    with pytest.raises(ValueError, match="real numbers"):
        model.project(Y.astype(complex))
    with pytest.raises(ValueError, match="starts"):
        model.project(Y, starts=0)
    with pytest.raises(ValueError, match="max_iter"):
        model.project(Y, max_iter=-1)


def test_batched_lbfgs_checks_its_arguments():
    def f(x, rows):
        return (x**2).sum(-1)

    x0 = torch.ones(3, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="history"):
        batched_lbfgs(f, x0, history=0)
    with pytest.raises(ValueError, match="NaN"):
        batched_lbfgs(f, torch.full((3, 2), math.nan, dtype=torch.float64))


# ---------------------------------------------------------------------------------------------- specs
@pytest.mark.parametrize(
    "node, message",
    [
        ({"name": "a", "columns": [[0, 10**12]], "latent_dim": 1}, "exceeds the limit"),
        ({"name": "a", "columns": [0], "children": 5, "latent_dim": 1}, "'children' must be a list"),
        ({"name": "a", "columns": [0], "latent_dim": 1, "rows": []}, "'rows' is empty"),
        ({"name": "a", "columns": [0], "latent_dim": -2}, "latent_dim"),
        ({"name": "a", "columns": [0], "latent_dim": 1.5}, "latent_dim"),
        ({"name": "a", "columns": [0], "latent_dim": 1, "noise": float("inf")}, "noise"),
        ({"name": "a", "columns": "0:3", "latent_dim": 1}, "columns"),
    ],
)
def test_bad_nodes_are_spec_errors(node, message):
    with pytest.raises(SpecError, match=message):
        TreeSpec.from_dict({"nodes": [node]})


def test_ranges_are_checked_against_the_data_width_before_expansion():
    with pytest.raises(SpecError, match="out of range"):
        TreeSpec.from_dict({"nodes": [{"name": "a", "columns": [[0, 100]], "latent_dim": 1}]}, num_columns=7)


def test_nodes_built_in_code_are_validated_too():
    from hgplvm import NodeSpec

    with pytest.raises(SpecError, match="latent_dim"):
        NodeSpec("a", 0, (0, 1))
    with pytest.raises(SpecError, match="rows"):
        NodeSpec("a", 1, (0,), rows=())


def test_a_long_chain_has_no_recursion_limit():
    n = 1100
    nodes = [{"name": "n0", "columns": [0], "latent_dim": 1}]
    nodes += [{"name": f"n{i}", "children": [f"n{i - 1}"], "latent_dim": 1} for i in range(1, n)]
    spec = TreeSpec.from_dict({"nodes": nodes})
    assert spec.roots == (f"n{n - 1}",)
    assert spec.bottom_up()[0] == "n0" and len(spec.top_down()) == n
    nodes[0]["columns"] = None
    nodes[0]["children"] = [f"n{n - 1}"]
    with pytest.raises(SpecError, match="cycle"):
        TreeSpec.from_dict({"nodes": nodes})
    with pytest.raises(SpecError, match="nested too deeply"):
        TreeSpec.from_json("[" * 100_000)


def test_warnings_module_is_quiet_for_good_data():
    with warnings.catch_warnings():
        warnings.simplefilter("error", TrainingWarning)
        HGPLVM(toy_tree(), toy_data(30))


def test_an_optimisers_trial_point_is_not_refused(model):
    """Latents that require grad (inside an optimiser) skip the finiteness check: the optimiser backs off."""
    nan = torch.full((1, 2), math.nan, dtype=torch.float64, requires_grad=True)
    ok = torch.zeros(1, 2, dtype=torch.float64)
    lp = model.latent_log_prior({"root": ok, "upper": nan, "lower": ok})
    assert torch.isnan(lp).all()
    with pytest.raises(ValueError, match="NaN"):
        model.latent_log_prior({"root": ok, "upper": nan, "lower": ok}, check=True)
