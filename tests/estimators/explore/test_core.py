"""The explorer's model side and callbacks' decoding, checked against the library (HGPLVM.decode,
children_means, LatentNode.predict, forward kinematics), without a browser."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators.explore import Explorer, fit_source, load_model
from skeleton import forward_kinematics
from skeleton.bvh import parse_bvh


def _fk(dm, features: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        R, t = dm.layout.from_features(torch.as_tensor(features))
        return forward_kinematics(dm.layout.skeleton, R, t, include_end_sites=True).numpy()


def test_node_eval_matches_predict(explorer, explore_model):
    model = explore_model.prior
    g = torch.Generator().manual_seed(1)
    for name in explorer.order:
        node, post = model.nodes[name], model.posteriors()[name]
        x = torch.randn(5, node.latent_dim, generator=g, dtype=torch.float64) * 1.5
        ev = explorer.evals[name]
        assert ev.fast  # the default kernel takes the direct path
        m, v = ev.predict(x, with_var=True, include_noise=True)
        with torch.no_grad():
            m0, v0 = node.predict(post, x, with_var=True, include_noise=True)
        np.testing.assert_allclose(m.numpy(), m0.numpy(), rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(v.numpy(), v0.numpy(), rtol=1e-9, atol=1e-12)
        J = ev.jacobian(x[0])
        J0 = torch.autograd.functional.jacobian(
            lambda z, node=node, post=post: node.predict(post, z[None], with_var=False)[0][0], x[0])
        np.testing.assert_allclose(J.numpy(), J0.numpy(), rtol=1e-7, atol=1e-9)


def test_root_click_decodes_as_hgplvm_decode(explorer, explore_model):
    """A move of the root gives every node the tree's decoding, and the columns of HGPLVM.decode."""
    model = explore_model.prior
    s0 = explorer.initial_state()
    s = explorer.move(s0, "root", {0: 0.7, 2: -0.4})
    x = torch.as_tensor(s["root"])[None]
    assert s["root"][0] == 0.7 and s["root"][2] == -0.4 and s["root"][1] == s0["root"][1]
    with torch.no_grad():
        dec = model.decode(x)
    for n in explorer.order:
        np.testing.assert_allclose(s[n], dec.latents[n][0].numpy(), rtol=1e-9, atol=1e-11, err_msg=n)
    mean, var = explorer.decode(s)
    np.testing.assert_allclose(mean, dec.mean[0].numpy(), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(var, dec.var[0].numpy(), rtol=1e-9, atol=1e-12)
    fast, none = explorer.decode(s, with_var=False)
    assert none is None
    np.testing.assert_array_equal(fast, mean)


def test_click_below_root_changes_only_the_subtree(explorer, explore_model):
    model = explore_model.prior
    s0 = explorer.initial_state()
    s = explorer.move(s0, "legs", {1: 1.3})
    with torch.no_grad():
        ch, _ = model.children_means("legs", torch.as_tensor(s["legs"])[None])
    for c in explorer.children["legs"]:
        np.testing.assert_allclose(s[c], ch[c][0].numpy(), rtol=1e-9, atol=1e-11)
    for n in ("root", "tail", "spine", "head"):
        np.testing.assert_array_equal(s[n], s0[n])
    leaf = explorer.move(s, "head", {0: -2.0})
    assert [n for n in explorer.order if not np.array_equal(leaf[n], s[n])] == ["head"]
    with pytest.raises(ValueError, match="no latent dimension 5"):
        explorer.move(s, "head", {5: 0.0})
    with pytest.raises(ValueError, match="not finite"):
        explorer.move(s, "head", {0: float("nan")})


def test_explain_finds_at_least_the_training_latent(explorer, explore_model):
    """At a training frame the ancestors' best latent explains the children at least as well as the
    frame's own training latent (one of the candidates), and the map covers the ancestor's grid."""
    model = explore_model.prior
    src = explorer.sources[0]
    i = 3
    state = explorer.frame_state(0, i)
    for n in explorer.order:
        np.testing.assert_array_equal(state[n], src.latents[n][i])
    expl = explorer.explain(state, "back_left_leg")
    assert list(expl) == ["legs", "root"]
    post = model.posteriors()["legs"]
    t = torch.as_tensor(np.concatenate([state[c] for c in explorer.children["legs"]]))
    with torch.no_grad():
        at_train = float(model.nodes["legs"].predictive_log_density(post, torch.as_tensor(state["legs"]), t))
    assert expl["legs"].log_density >= at_train - 1e-9
    g = explorer.grid("legs")
    assert expl["legs"].grid_map.shape == g.shade.shape
    assert np.isfinite(expl["legs"].grid_map).all()
    assert explorer.explain(state, "root") == {}
    with pytest.raises(ValueError, match="leaf"):
        explorer.best_latent("head", np.zeros(2))


def test_grid_and_dims(explorer):
    ls = explorer.model.nodes["root"].lengthscale.detach().numpy()
    assert explorer.default_dims["root"] == tuple(int(v) for v in np.argsort(ls)[:2])
    g = explorer.grid("root", (2, 0))
    assert g.shade.shape == (explorer.grid_size, explorer.grid_size)
    assert 0.0 <= g.shade.min() and g.shade.max() <= 1.0
    # far from every training latent the GP knows nothing: relative variance near 1 at a grid corner
    # is not guaranteed, but the least pinned cell must be less pinned than the most pinned one
    assert g.shade.max() > g.shade.min()
    with pytest.raises(ValueError, match="two different dimensions"):
        explorer.check_dims("root", (1, 1))
    with pytest.raises(ValueError, match="no node"):
        explorer.grid("nose")


def test_pose_spread_and_views(explorer, explore_model):
    from estimators.explore.app import view_figures

    s = explorer.move(explorer.initial_state(), "root", {0: 0.2})
    mean, var = explorer.decode(s)
    pose = explorer.pose(mean, var)
    np.testing.assert_allclose(pose.joints, _fk(explore_model, mean), atol=1e-12)
    assert pose.spread.shape == (pose.joints.shape[0],) and (pose.spread > 0).all()
    wider = explorer.pose(mean, 4 * var).spread
    assert (wider > pose.spread).all()
    assert 1.5 < float(np.median(wider / pose.spread)) < 2.5
    assert not explorer.pose(mean, None).spread.any()
    # the callbacks' pose figure is FK of HGPLVM.decode's mean
    with torch.no_grad():
        dec = explore_model.prior.decode(torch.as_tensor(s["root"])[None])
    joints = _fk(explore_model, dec.mean[0].numpy())
    main, _ = view_figures(explorer, s, None, 0, False)
    got = np.stack([main["data"][1][k] for k in "xyz"], 1)
    np.testing.assert_allclose(got, joints, atol=1e-4)


def test_bvh_export_round_trips(explorer):
    s = explorer.move(explorer.initial_state(), "root", {1: -0.5})
    text = explorer.bvh_text(s)
    m = parse_bvh(text, unit="cm")
    mean, _ = explorer.decode(s, with_var=False)
    np.testing.assert_allclose(m.positions(include_end_sites=True)[0], explorer.joints(mean), atol=2e-4)


def test_plain_hgplvm_file_shows_columns(tmp_path, explore_model):
    pytest.importorskip("dash")
    from estimators.explore import build_app

    path = tmp_path / "plain.safetensors"
    explore_model.prior.save(path)
    model, layout, info = load_model(path)
    assert layout is None and info == {}
    ex = Explorer(model, None, grid_size=8)
    s = ex.move(ex.initial_state(), "root", {0: 1.0})
    mean, var = ex.decode(s)
    with torch.no_grad():
        dec = model.decode(torch.as_tensor(s["root"])[None])
    np.testing.assert_allclose(mean, dec.mean[0].numpy(), rtol=1e-9, atol=1e-10)
    with pytest.raises(ValueError, match="no skeleton"):
        ex.bvh_text(s)
    app = build_app(ex)
    r = app.server.test_client().get("/_dash-layout")
    assert r.status_code == 200 and b"decoded columns" in r.data


def test_fit_source(tmp_path, explorer, explore_model):
    from estimators.fitting import fit_to_joints

    clip = explorer.sources[1]
    truth = _fk(explore_model, clip.features[:3])
    res = fit_to_joints(explore_model, truth, starts=2, fine_iter=10)
    path = tmp_path / "fit.npz"
    res.save_npz(path)
    jpath = tmp_path / "joints.npy"
    np.save(jpath, truth)
    ex = Explorer(explore_model.prior, explore_model.layout, grid_size=8)
    src = fit_source(ex, path, jpath)
    assert src.num_frames == 3 and src.observed.shape == truth.shape
    st = ex.frame_state(len(ex.sources) - 1, 1)
    for n in ex.order:
        np.testing.assert_allclose(st[n], res.latents[n][1])
    from estimators.explore.figures import fit_figure

    fig = fit_figure(ex, src, 1)
    P = np.stack([[v for v in fig["data"][0][k] if v is not None] for k in "xyz"], 1)
    drawn = np.isclose(P[:, None], res.joints[1][None], atol=1e-4).all(-1).any(0)
    assert drawn.all()  # every fitted joint of frame 1 is a bone end in the fit view
    up = fig["layout"]["scene"]["camera"]["up"]
    np.testing.assert_allclose([up[k] for k in "xyz"], res.rotation[0][:, 1], atol=1e-12)
    np.save(tmp_path / "bad.npy", truth[:2])
    with pytest.raises(ValueError, match="observed joints"):
        fit_source(ex, path, tmp_path / "bad.npy")
    np.savez(tmp_path / "nolatent.npz", joints=truth)
    with pytest.raises(ValueError, match="no latent_"):
        fit_source(ex, tmp_path / "nolatent.npz")


def test_cli_errors(tmp_path, capsys):
    from estimators.cli import build_parser, main

    args = build_parser(["explore"]).parse_args(["explore", "m.safetensors", "--port", "0"])
    assert args.host == "127.0.0.1" and args.port == 0
    assert main(["explore", str(tmp_path / "missing.safetensors")]) == 2
    assert "no model file" in capsys.readouterr().err
    # checked before the model is read (the port was checked only after the clips were projected)
    for bad in (["--port", "70000"], ["--grid", "1"], ["--threads", "0"], ["--clips-every", "0"]):
        with pytest.raises(SystemExit):
            build_parser(["explore"]).parse_args(["explore", "m.safetensors", *bad])
        assert bad[0] in capsys.readouterr().err
    assert main(["explore", str(tmp_path / "missing.safetensors"), "--clips-every", "2"]) == 2
    assert "--clips-every / --clips-max-frames go with --clips" in capsys.readouterr().err


def test_source_with_some_nodes_follows_the_tree(explorer, explore_model):
    """A source that stores the root and one leaf: the leaf keeps its values, the rest decode from the root."""
    from estimators.explore import Source

    ex = Explorer(explore_model.prior, explore_model.layout, grid_size=8)
    root = np.array([[0.3, -0.2, 0.5], [1.0, 0.0, -1.0]])
    head = np.array([[2.0, 2.0], [-2.0, -2.0]])
    ex.add_source(Source("partial", "fit", {"root": root, "head": head}))
    st = ex.frame_state(len(ex.sources) - 1, 1)
    with torch.no_grad():
        dec = explore_model.prior.decode(torch.as_tensor(root[1:]))
    for n in ex.order:
        want = head[1] if n == "head" else dec.latents[n][0].numpy()
        np.testing.assert_allclose(st[n], want, rtol=1e-9, atol=1e-11, err_msg=n)
    with pytest.raises(ValueError, match=r"must be \(T, 2\)"):
        ex.add_source(Source("bad", "fit", {"head": np.zeros((2, 3))}))
