"""How sure is the fit? Posterior samples of the latents (emcee) and per-joint credible ellipsoids.

The story: one frame of a MANN test clip (a procedural trot without the shared data), seen through a
simulated keypoint network with Gaussian noise (2 cm on camera x/y, 4 cm on depth, no outliers) and one
leg occluded. ``estimators.sampling.sample_pose_posterior`` fits the frame (``fit_to_joints``) and then
samples, with emcee, the posterior of every node's latent and of the rigid transform (yaw about the
vertical and translation) given the visible joints under that noise model, the tree as the prior over
the latents::

    log p(z, yaw, t | x) = log p_tree(z) + sum_j c_j log N(x_j; R(yaw) FK(decode(z))_j + t, diag(sigma^2))

(``c_j`` = 0 for the occluded joints). Every sample is decoded to a pose; the spread of each joint over
the samples gives its 95 % credible ellipsoid. The occluded leg's leaf latent is held only by the tree.
The script prints how many joints' true positions fall inside their ellipsoids: the posterior describes
the model's belief under the stated noise, and with a prior trained on a few hundred frames of other clips
it can be overconfident (fewer than 95 % inside); it is not a calibrated error bar.

Figures: ``uncertainty_corner.png`` (corner plot of the root's, the occluded leg's and a visible leg's
latent samples, the sampler's start marked) and ``uncertainty_ellipsoids.png`` (the mean sampled pose
with per-joint ellipsoids beside the truth, and every joint's spread).

Run::

    python examples/uncertainty.py
    CI=1 python examples/uncertainty.py --out out/figs
"""

from __future__ import annotations

import sys
from pathlib import Path

import corner
import matplotlib.pyplot as plt
import numpy as np
from _common import ROOT, get_dog_model, load_dog_data, parse_args, save_figure
from fit_noisy_joints import test_motion

from estimators.dog import DogModel
from estimators.sampling import sample_pose_posterior
from estimators.simulate import NOISE_PRESETS, point_parts, simulate_network, with_overrides
from skeleton import dogs
from skeleton import plot as splot


def main() -> None:
    def extra(p):
        p.add_argument("--model", default=str(ROOT / "out" / "dog_model.safetensors"),
                       help="model saved by train_dog.py (trained here when missing or not matching)")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    frames, iters, steps, burn = (150, 30, 200, 80) if args.quick else (300, 150, 3000, 1000)
    data = load_dog_data(frames=frames, fps=15.0, seed=args.seed)
    prior = get_dog_model(Path(args.model), data, iters, args.seed)
    model = DogModel(prior, data.layout, {"source": data.source})
    sk = data.skeleton

    motion, what = test_motion(8, 15.0)
    truth_world = motion.positions()[4:5]  # one frame
    parts = point_parts(dogs.MANN_PARTS, sk.names)
    noise = with_overrides(NOISE_PRESETS["default"], outlier_rate=0.0, occlusion_rate=1.0)
    sim = simulate_network(truth_world, parts, noise, seed=args.seed + 1)
    occ = sim.occluded[0]
    leg = sorted({parts[j] for j in np.flatnonzero(occ)})
    print(f"{what}, frame 4: occluded {leg} ({int(occ.sum())} joints)")
    sigma = (noise.sigma_xy, noise.sigma_xy, noise.sigma_z)
    post = sample_pose_posterior(model, sim.joints, sim.confidence, sigma=sigma, free="all", rotation="yaw",
                                 steps=steps, burn=burn, seed=args.seed, progress=sys.stderr.isatty())
    chain = post.samples[0]
    names = list(post.parameter_names)
    tau = post.autocorr_time[0]
    print(f"emcee over {len(names)} parameters ({', '.join(names[:3])}, ..., {', '.join(names[-4:])}): "
          f"{post.num_walkers} walkers x {steps} steps ({burn} burn-in), acceptance "
          f"{post.acceptance_fraction[0].mean():.2f}, autocorrelation times {tau.min():.0f}-{tau.max():.0f} "
          f"steps; {len(chain)} samples kept, sampling took {post.info.get('seconds', float('nan')):.0f} s")
    if not bool(post.autocorr_reliable[0]):
        print("note: the chain is shorter than 50 autocorrelation times; the spread is a rough estimate")

    # 1. corner plot: the root latent and the latents of the occluded leg and of a visible leg
    other = next(p for p in ("front_left_leg", "back_left_leg", "front_right_leg") if p not in leg)
    show = [n for n in names if n.startswith(("root[", f"{leg[0]}[", f"{other}["))]
    cols = [names.index(n) for n in show]
    fig = corner.corner(chain[:, cols], labels=[n + (" (occl.)" if n.startswith(leg[0]) else "") for n in show],
                        truths=post.start[0, cols], truth_color="tab:red", quantiles=[0.16, 0.5, 0.84],
                        show_titles=True, title_kwargs={"fontsize": 8}, label_kwargs={"fontsize": 9})
    fig.suptitle(f"posterior latents given one noisy frame with the {leg[0]} occluded ({len(chain)} samples;\n"
                 f"red: the sampler's start, the MAP). The occluded leg's latent is held only by the tree",
                 fontsize=10, y=1.03)
    save_figure(fig, args.out / "uncertainty_corner.png", args.dpi)

    # 2. ellipsoids
    mean, cov = splot.joint_covariances(post.joint_samples[0])
    size = np.sqrt(np.trace(cov, axis1=1, axis2=2))  # RMS radius of each joint's cloud
    print(f"RMS spread of the sampled joints: visible {100 * size[~occ].mean():.1f} cm, "
          f"occluded {100 * size[occ].mean():.1f} cm")
    d = sim.truth[0] - mean
    # a joint whose samples hardly move in some direction has a (nearly) singular covariance:
    # (0.1 mm)^2 is added to every joint's covariance before inverting
    m2 = np.einsum("ji,jik,jk->j", d, np.linalg.inv(cov + 1e-8 * np.eye(3)), d)
    inside = m2 <= splot.ellipsoid_radius(0.95) ** 2
    print(f"the truth lies inside its joint's 95 % ellipsoid for {int(inside.sum())} of {len(inside)} joints "
          f"(visible {int(inside[~occ].sum())}/{int((~occ).sum())}, occluded {int(inside[occ].sum())}/{int(occ.sum())}); "
          f"mean error of the mean pose {100 * np.linalg.norm(d, axis=-1).mean():.1f} cm")
    fig = plt.figure(figsize=(10, 4.8))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    splot.plot_pose(sim.truth[0], sk, ax=ax, color="tab:green", linewidth=1.0, markersize=4, set_limits=False,
                    label="truth", linestyle="--")
    splot.plot_ellipsoids(mean, cov, sk, level=0.95, magnify=1.0, ax=ax, label="mean of the sampled poses")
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
