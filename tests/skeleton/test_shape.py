"""Bone lengths and the PCA shape model (synthetic recovery; the shipped dog model regenerates from the CSV)."""

from __future__ import annotations

import json
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import torch

from skeleton import forward_kinematics
from skeleton.dogs import mann_skeleton, rgbd_dog_skeleton
from skeleton.rotations import axis_angle_to_matrix
from skeleton.shape import (
    MANN_SHAPE_GROUPS,
    ShapeModel,
    bone_lengths,
    bone_names,
    fit_dog_shape_model,
    read_dog_bone_lengths,
)
from tests.conftest import ROOT, require_data


def random_pose(sk, n, seed):
    rng = np.random.default_rng(seed)
    R = axis_angle_to_matrix(torch.from_numpy(rng.normal(scale=0.7, size=(n, sk.num_joints, 3))))
    return R, torch.from_numpy(rng.normal(size=(n, 3)))


def test_bone_lengths_of_skeleton_and_of_posed_joints_agree():
    sk = mann_skeleton()
    L = bone_lengths(sk)
    assert L.shape == (sk.num_joints + sk.num_end_sites,) and L[0] == 0
    assert np.allclose(L[: sk.num_joints], sk.bone_lengths())
    assert np.allclose(L[sk.num_joints :], np.linalg.norm(sk.end_site_offsets, axis=1))
    R, p = random_pose(sk, 4, 0)
    P = forward_kinematics(sk, R, p, include_end_sites=True)
    Lp = bone_lengths(P, sk)
    assert Lp.shape == (4, 27) and torch.allclose(Lp, torch.from_numpy(L).expand(4, -1), atol=1e-12)
    assert np.allclose(bone_lengths(P[:, :21].numpy(), sk), L[:21])  # joints only, numpy
    Pg = P.clone().requires_grad_(True)
    bone_lengths(Pg, sk).sum().backward()
    assert torch.isfinite(Pg.grad).all()  # the root's zero-length bone has a finite gradient
    with pytest.raises(ValueError, match="shape"):
        bone_lengths(P[:, :20], sk)
    with pytest.raises(ValueError, match="needs the skeleton"):
        bone_lengths(P)


def synthetic_dogs(n, seed):
    """Skeletons varying in a known 2-D subspace of log ratios."""
    sk = mann_skeleton()
    rng = np.random.default_rng(seed)
    B = sk.num_joints + sk.num_end_sites
    live = bone_lengths(sk) > 0
    basis = rng.normal(size=(2, B)) * live
    coef = rng.normal(size=(n, 2)) * [0.3, 0.1]
    ratios = np.exp(coef @ basis)
    dogs = [
        sk.with_offsets(sk.offsets * ratios[i, :21, None], sk.end_site_offsets * ratios[i, 21:, None]) for i in range(n)
    ]
    return sk, dogs, basis


def test_fit_recovers_a_known_subspace_and_inverts():
    sk, dogs, basis = synthetic_dogs(30, 1)
    model = ShapeModel.fit(dogs, reference=sk)
    assert model.num_components == 2  # 99 % of the variance needs both, a third has none
    # the components span the generating basis
    proj = basis @ model.components.T @ model.components
    assert np.allclose(proj, basis, atol=1e-8)
    L = np.stack([bone_lengths(d) for d in dogs])
    c = model.coefficients(L)
    assert c.shape == (30, 2)
    assert np.allclose(model.lengths(c), L, rtol=1e-10)
    # joints only (no end sites) gives the same coefficients, and the reconstructed skeletons match
    assert np.allclose(model.coefficients(L[:, :21]), c, atol=1e-8)
    rec = model.reconstruct(c[3])
    assert rec.allclose(dogs[3], atol=1e-10)
    # coefficients are standardised: unit variance over the fitted dogs
    assert np.allclose(c.var(0, ddof=1), 1, atol=1e-8)
    with pytest.raises(ValueError, match="n_components"):
        ShapeModel.fit(dogs, reference=sk, n_components=5)


def test_prior_sampling_apply_and_differentiable_offsets():
    sk, dogs, _ = synthetic_dogs(20, 2)
    model = ShapeModel.fit(dogs, reference=sk, n_components=2)
    a, b = model.sample(3, seed=7), model.sample(3, seed=7)
    assert all(x.allclose(y, atol=0) for x, y in zip(a, b, strict=True))
    assert not a[0].allclose(a[1])
    c = torch.tensor([[0.5, -1.0], [0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    lp = model.log_prior(c)
    assert torch.allclose(lp, -0.5 * (c * c).sum(-1) - np.log(2 * np.pi))
    lp.sum().backward()
    assert torch.allclose(c.grad, -c.detach())
    off = model.offsets(c, include_end_sites=True)
    assert off.shape == (2, 27, 3)
    assert torch.allclose(off[1, :21], torch.tensor(model.mean.offsets))
    g = torch.autograd.grad(off.square().sum(), c)[0]
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    # FK with the model's offsets reproduces reconstruct()
    R, p = random_pose(sk, 1, 3)
    c0 = np.array([0.5, -1.0])
    P1 = forward_kinematics(sk, R, p, offsets=model.offsets(c0), include_end_sites=True,
                            end_site_offsets=model.offsets(c0, include_end_sites=True)[21:])
    P2 = forward_kinematics(model.reconstruct(c0), R, p, include_end_sites=True)
    assert torch.allclose(P1, P2, atol=1e-12)
    # apply scales another skeleton of the same topology by the same ratios
    other = dogs[0]
    out = model.apply(other, c0)
    ratio = np.exp(model.log_ratios(c0))
    assert np.allclose(out.offsets, other.offsets * ratio[:21, None])
    with pytest.raises(ValueError, match="topology"):
        model.apply(rgbd_dog_skeleton(), c0)
    with pytest.raises(ValueError, match="coefficients"):
        model.log_prior(np.zeros(3))


def test_save_and_load_roundtrip(tmp_path):
    sk, dogs, _ = synthetic_dogs(10, 4)
    model = ShapeModel.fit(dogs, reference=sk, n_components=2, metadata={"note": "synthetic"})
    path = tmp_path / "shape.json"
    model.save(path)
    back = ShapeModel.load(path, sk)
    assert np.array_equal(back.components, model.components) and back.metadata["note"] == "synthetic"
    with pytest.raises(ValueError, match="reference bone"):
        ShapeModel.load(path, dogs[1])
    assert [p.name for p in tmp_path.iterdir()] == ["shape.json"]  # no temporary file left


@pytest.fixture(scope="module")
def dog_csv() -> Path:
    return require_data("dog-shapes", "bone_lengths_12_dogs_m.csv")


def test_dog_table_reading_drops_the_puppy(dog_csv):
    breeds, columns, L = read_dog_bone_lengths(dog_csv)
    assert len(breeds) == 11 and "Bernese Puppy" not in breeds and L.shape == (11, 20)
    assert columns[6] == "5-7" and np.all(L > 0.03) and np.all(L < 0.7)


def test_shipped_dog_models_regenerate_from_the_csv(dog_csv):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import make_skeleton_data
    finally:
        sys.path.remove(str(ROOT / "bench"))
    fresh = make_skeleton_data.shape_models(dog_csv.parents[1])
    for name, content in fresh.items():
        shipped = json.loads(resources.files("skeleton").joinpath("data", name).read_text())
        assert shipped["bone_names"] == content["bone_names"]
        assert shipped["metadata"]["dogs"] == content["metadata"]["dogs"]
        for key in ("mean_log_ratio", "components", "variances", "reference_lengths_m"):
            assert np.allclose(shipped[key], content[key], rtol=0, atol=1e-12), (name, key)
        assert "InterPet4D" in shipped["metadata"]["attribution"] and "CC BY-NC 4.0" in shipped["metadata"]["licence"]


def test_default_dog_model_is_plausible(dog_csv):
    model = ShapeModel.default_dog("mann")
    sk = mann_skeleton()
    assert model.num_components == 4 and model.bone_names == bone_names(sk)
    assert np.allclose(model.mean_lengths, bone_lengths(sk), atol=1e-12)  # the mean is the reference
    # size explains most of the variance: the first component scales every measured bone the same way
    first = model.components[0][bone_lengths(sk) > 0]
    assert np.all(first > 0) and model.metadata["explained_variance_ratio"][0] > 0.8
    # fitting again from the CSV names the same 11 dogs
    m2 = fit_dog_shape_model(dog_csv, sk, MANN_SHAPE_GROUPS, n_components=4)
    breeds, _, _ = read_dog_bone_lengths(dog_csv)
    assert m2.metadata["dogs"] == list(breeds)
    samples = model.sample(200, seed=0)
    total = np.array([bone_lengths(s)[1:].sum() for s in samples])
    ref = bone_lengths(sk)[1:].sum()
    # sampled dogs range from toy to giant breeds but stay dogs: within a factor 4 of the reference
    assert 0.25 < total.min() / ref < 0.8 and 1.25 < total.max() / ref < 4
    rg = ShapeModel.default_dog("rgbd_dog")
    assert rg.num_bones == 43 and rg.reconstruct(np.zeros(4)).allclose(rgbd_dog_skeleton())
