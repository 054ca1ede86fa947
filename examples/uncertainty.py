"""How sure is the fit? Posterior samples of the root latent (emcee) and per-joint credible ellipsoids.

The story: one frame of a MANN test clip (a procedural trot without the shared data), seen through a
simulated keypoint network with Gaussian noise (2 cm on camera x/y, 4 cm on depth, no outliers) and one
leg occluded. ``estimators.fit_to_joints`` (``free="all"``) finds every node's latent and the rigid
transform; then ``emcee`` samples the posterior of all latents ``z`` (every node's, concatenated) given
the visible joints,

    log p(z | x) = log p_tree(z) + sum_j W_j log N(x_j; R FK(decode(z_leaves))_j + t, diag(sigma^2)) + const,

where ``p_tree`` is the tree as a prior (:meth:`hgplvm.HGPLVM.latent_log_prior`: the root's N(0, I) and
every internal node's predictive density of its children's latents), the rigid transform (R, t) is held
at the fit and W are the fit's per-joint weights (0 for occluded joints). Every sample is decoded to a
pose; the spread of each joint over the samples gives its 95 % credible ellipsoid. The occluded leg's
leaf latent is held only by the tree, which is what its spread shows (the printed numbers say how much).
The script also prints how many joints' true positions fall inside their ellipsoids: with the transform
held fixed and a prior trained on a few hundred frames of other clips, expect the posterior to be
overconfident (fewer than 95 % inside); it describes the model's belief, not a calibrated error bar.

Figures: ``uncertainty_corner.png`` (corner plot of the root's, the occluded leg's and a visible leg's
latent samples, the fit marked) and ``uncertainty_ellipsoids.png`` (the mean sampled pose with
per-joint ellipsoids beside the truth, and every joint's spread).

This sampler is written here with emcee directly, over the latents with the transform fixed. The project's own sampling API (``estimators`` sampling, a separate issue) was not available
when this example was written; when it lands, this example should call it instead.

Run::

    python examples/uncertainty.py
    CI=1 python examples/uncertainty.py --out /tmp/figs
"""

from __future__ import annotations

import sys
from pathlib import Path

import corner
import emcee
import matplotlib.pyplot as plt
import numpy as np
import torch
from _common import ROOT, get_dog_model, load_dog_data, parse_args, save_figure
from fit_noisy_joints import test_motion

from estimators.dog import DogModel
from estimators.fitting import fit_to_joints
from estimators.simulate import SETTINGS, point_parts, simulate_network, with_overrides
from skeleton import dogs, forward_kinematics
from skeleton import plot as splot


def main() -> None:
    def extra(p):
        p.add_argument("--model", default=str(ROOT / "out" / "dog_model.safetensors"),
                       help="model saved by train_dog.py (trained here when missing or not matching)")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    frames, iters, steps, burn = (150, 30, 200, 80) if args.quick else (300, 150, 5000, 1500)
    data = load_dog_data(frames=frames, fps=15.0, seed=args.seed)
    prior = get_dog_model(Path(args.model), data, iters, args.seed)
    model = DogModel(prior, data.layout, {"source": data.source})
    layout, sk = data.layout, data.skeleton

    motion, what = test_motion(8, 15.0)
    truth_world = motion.positions()[4:5]  # one frame
    parts = point_parts(dogs.MANN_PARTS, sk.names)
    noise = with_overrides(SETTINGS["default"], outlier_rate=0.0, occlusion_rate=1.0)
    sim = simulate_network(truth_world, parts, noise, seed=args.seed + 1)
    occ = sim.occluded[0]
    leg = sorted({parts[j] for j in np.flatnonzero(occ)})
    print(f"{what}, frame 4: occluded {leg} ({int(occ.sum())} joints)")
    fit = fit_to_joints(model, sim.joints, sim.confidence, free="all", loss="squared")
    sigma = np.array([noise.sigma_xy, noise.sigma_xy, noise.sigma_z])

    R = torch.as_tensor(fit.rotation[0])
    t = torch.as_tensor(fit.translation[0])
    x = torch.as_tensor(np.nan_to_num(sim.joints[0]))
    w = torch.as_tensor(fit.weights[0])  # 0 for the occluded joints
    sig = torch.as_tensor(sigma)
    names = list(prior.spec.top_down())  # the state: every node's latent, concatenated
    dims = [prior.nodes[n].latent_dim for n in names]
    cuts = np.cumsum([0] + dims)

    def split(z: torch.Tensor) -> dict[str, torch.Tensor]:
        return {n: z[:, cuts[i]:cuts[i + 1]] for i, n in enumerate(names)}

    def poses(z: torch.Tensor) -> torch.Tensor:
        """(B, sum q) all latents -> (B, J, 3) camera-space joints (the leaves' latents decode)."""
        mean, _ = prior.decode_latents(split(z), with_var=False)
        rot, root = layout.from_features(mean)
        return forward_kinematics(sk, rot, root) @ R.T + t

    z_fit = torch.as_tensor(np.concatenate([fit.latents[n][0] for n in names]))[None]
    with torch.no_grad():
        check = float((poses(z_fit)[0] - torch.as_tensor(fit.joints[0])).abs().max())
    print(f"our forward map at the fitted latents reproduces fit_to_joints' joints to {check:.1e} m")

    def log_prob(z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            zt = torch.as_tensor(z)
            r2 = (((poses(zt) - x) / sig) ** 2).sum(-1)  # (B, J)
            lp = prior.latent_log_prior(split(zt)) - 0.5 * (w * r2).sum(-1)
            return torch.nan_to_num(lp, nan=-np.inf).numpy()

    q = z_fit.shape[1]
    nw = 2 * q + 8
    rng = np.random.default_rng(args.seed)
    p0 = z_fit.numpy() + 1e-3 * rng.standard_normal((nw, q))
    sampler = emcee.EnsembleSampler(nw, q, log_prob, vectorize=True)
    sampler.random_state = np.random.RandomState(args.seed).get_state()  # seeded stretch moves
    sampler.run_mcmc(p0, steps, progress=sys.stderr.isatty())
    chain = sampler.get_chain(discard=burn, flat=True)
    acc = float(np.mean(sampler.acceptance_fraction))
    tau = sampler.get_autocorr_time(discard=burn, quiet=True)
    print(f"emcee over all {q} latent dimensions of {len(names)} nodes: {nw} walkers x {steps} steps "
          f"({burn} burn-in), acceptance {acc:.2f}, autocorrelation times {tau.min():.0f}-{tau.max():.0f} "
          f"steps; {len(chain)} samples kept")
    if steps - burn < 50 * np.max(tau):
        print("note: the chain is shorter than 50 autocorrelation times; the spread is a rough estimate")

    # 1. corner plot: the root latent and the latents of the occluded leg and of a visible leg
    other = next(p for p in ("front_left_leg", "back_left_leg", "front_right_leg") if p not in leg)
    show = [("root", k) for k in range(prior.nodes["root"].latent_dim)]
    show += [(leg[0], k) for k in range(prior.nodes[leg[0]].latent_dim)]
    show += [(other, k) for k in range(prior.nodes[other].latent_dim)]
    cols = [cuts[names.index(n)] + k for n, k in show]
    fig = corner.corner(chain[:, cols], labels=[f"{n}[{k}]" + (" (occl.)" if n in leg else "") for n, k in show],
                        truths=z_fit.numpy()[0, cols], truth_color="tab:red", quantiles=[0.16, 0.5, 0.84],
                        show_titles=True, title_kwargs={"fontsize": 8}, label_kwargs={"fontsize": 9})
    fig.suptitle(f"posterior latents given one noisy frame with the {leg[0]} occluded ({len(chain)} samples;\n"
                 f"red: fit_to_joints' estimate). The occluded leg's latent is held only by the tree", fontsize=10,
                 y=1.03)
    save_figure(fig, args.out / "uncertainty_corner.png", args.dpi)

    # 2. ellipsoids
    sub = chain[rng.choice(len(chain), size=min(len(chain), 2000), replace=False)]
    with torch.no_grad():
        S = poses(torch.as_tensor(sub)).numpy()
    mean, cov = splot.joint_covariances(S)
    size = np.sqrt(np.trace(cov, axis1=1, axis2=2))  # RMS radius of each joint's cloud
    print(f"RMS spread of the sampled joints: visible {100 * size[~occ].mean():.1f} cm, "
          f"occluded {100 * size[occ].mean():.1f} cm")
    d = sim.truth[0] - mean
    # the root's position varies only in height while the transform is held fixed: its covariance is
    # singular, so (0.1 mm)^2 is added to every joint's covariance before inverting
    m2 = np.einsum("ji,jik,jk->j", d, np.linalg.inv(cov + 1e-8 * np.eye(3)), d)
    inside = m2 <= splot.ellipsoid_radius(0.95) ** 2
    print(f"the truth lies inside its joint's 95 % ellipsoid for {int(inside.sum())} of {len(inside)} joints "
          f"(visible {int(inside[~occ].sum())}/{int((~occ).sum())}, occluded {int(inside[occ].sum())}/{int(occ.sum())}); "
          f"mean error of the mean pose {100 * np.linalg.norm(d, axis=-1).mean():.1f} cm")
    fig = plt.figure(figsize=(10, 4.8))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    splot.plot_pose(sim.truth[0], sk, ax=ax, color="tab:green", linewidth=1.0, markersize=4, set_limits=False,
                    label="truth", linestyle="--")
    splot.plot_ellipsoids(mean, cov, sk, level=0.95, magnify=3.0, ax=ax, label="mean of the sampled poses")
    ax.view_init(elev=15, azim=-60)
    ax.set_title("95 % credible ellipsoid of every joint (camera space, m)", fontsize=10)
    ax2 = fig.add_subplot(1, 2, 2)
    order = np.argsort(parts, kind="stable")
    cols = ["tab:red" if occ[j] else "tab:blue" for j in order]
    ax2.barh(np.arange(len(order)), 100 * size[order], color=cols)
    ax2.set_yticks(np.arange(len(order)), [f"{sk.names[j]} ({parts[j]})" for j in order], fontsize=6)
    ax2.set_xlabel("RMS spread of the joint over the posterior samples (cm)")
    ax2.set_title("per-joint spread (red: occluded joints)", fontsize=10)
    ax2.invert_yaxis()
    fig.suptitle(f"{what}, one frame with noise and the {leg[0]} occluded", fontsize=10)
    fig.tight_layout()
    save_figure(fig, args.out / "uncertainty_ellipsoids.png", args.dpi)


if __name__ == "__main__":
    main()
