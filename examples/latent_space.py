"""Look at the latent spaces of the dog H-GPLVM, and walk through the root's.

Uses the model that ``train_dog.py`` saved (``--model``) when it was trained on the same frames, else
trains one (same data and tree as ``train_dog.py``). Figures:

* ``latent_space_root.png`` -- the root's latent space: its two most relevant dimensions (the smallest
  ARD lengthscales, written on the axes), the GP's posterior variance relative to its prior shaded
  behind the training latents (white: the data pin the function down; black: the model knows nothing),
  points coloured by clip and each clip's frames joined in time order;
* ``latent_space_parts.png`` -- the same for the ``legs`` node and the seven body-part leaves: every part
  has its own small latent space, and the parts' spaces are what the root ties together;
* ``latent_space_walk.png`` -- five root latents on a straight line from the most typical training
  frame (nearest the mean of the root latents) to the most unusual one (farthest from it), letters
  A-E, and the poses they decode to. Where the line leaves the data (dark shading) the decoded
  pose is the GP's guess, drawn in grey; the title of each pose gives the relative variance there.

Run::

    python examples/latent_space.py
    CI=1 python examples/latent_space.py --out out/figs
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from _common import ROOT, get_dog_model, load_dog_data, parse_args, pose_fn, save_figure
from matplotlib.ticker import MaxNLocator

from hgplvm import plot as hplot
from skeleton import plot as splot


def main() -> None:
    def extra(p):
        p.add_argument("--model", default=str(ROOT / "out" / "dog_model.safetensors"),
                       help="model saved by train_dog.py (trained here when missing or not matching)")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    frames, iters = (150, 30) if args.quick else (300, 150)
    data = load_dog_data(frames=frames, fps=15.0, seed=args.seed)
    model = get_dog_model(Path(args.model), data, iters, args.seed)
    label_name = "MANN clip" if data.source == "MANN" else "gait"

    # 1. the root
    ax = hplot.plot_latent(model, "root", labels=data.clip, label_name=label_name,
                           title=f"root latent space (q = {model.nodes['root'].latent_dim}), "
                                 f"{data.Y.shape[0]} frames")
    ax.figure.set_size_inches(6.4, 4.8)
    save_figure(ax.figure, args.out / "latent_space_root.png", args.dpi)

    # 2. the parts
    names = ["legs", "tail", "spine", "head", "back_left_leg", "front_left_leg", "back_right_leg",
             "front_right_leg"]
    fig, axs = plt.subplots(2, 4, figsize=(15, 7), layout="constrained")
    for name, ax in zip(names, axs.flat, strict=True):
        hplot.plot_latent(model, name, ax=ax, labels=data.clip, colorbar=False, legend=False, point_size=8,
                          resolution=45)
    handles, labels = axs.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, title=label_name, loc="outside lower center", ncol=len(labels), fontsize=9)
    import matplotlib as mpl

    cb = fig.colorbar(mpl.cm.ScalarMappable(mpl.colors.Normalize(0, 1), "Greys"), ax=axs, shrink=0.6,
                      pad=0.01)
    cb.set_label("posterior / prior variance of the node's GP\n(0 = pinned by data, 1 = unknown)")
    fig.suptitle("latent spaces of the legs node and the seven body-part leaves (two most relevant dimensions)")
    save_figure(fig, args.out / "latent_space_parts.png", args.dpi)

    # 3. a walk through the root's latent space
    X = model.nodes["root"].X.detach()
    dims = hplot.relevant_dims(model, "root")
    dist = ((X - X.mean(0)) ** 2).sum(1)
    a, b = int(dist.argmin()), int(dist.argmax())  # the most typical and the most unusual frame
    ts = np.linspace(0.0, 1.0, 5)
    path = torch.stack([(1 - t) * X[a] + t * X[b] for t in ts])
    with torch.no_grad():
        dec = model.decode(path)
        node = model.nodes["root"]
        _, var = node.predict(model.posteriors()["root"], path)
        rel = (var / node.kernel(path, diag=True)).numpy()
    f = pose_fn(data.layout)
    fig = plt.figure(figsize=(15, 7.5))
    gs = fig.add_gridspec(2, 5, height_ratios=[1.25, 1])
    ax = fig.add_subplot(gs[0, 1:4])
    hplot.plot_latent(model, "root", ax=ax, labels=data.clip, label_name=label_name, point_size=10,
                      title=f"root latent space: from the most typical frame (A, frame {a}) "
                            f"to the most unusual (E, frame {b})")
    pp = path.numpy()
    ax.plot(pp[:, dims[0]], pp[:, dims[1]], "r-", lw=1.5, zorder=4)
    for k, letter in enumerate("ABCDE"):
        ax.annotate(letter, (pp[k, dims[0]], pp[k, dims[1]]), fontsize=12, fontweight="bold", color="red",
                    xytext=(4, 4), textcoords="offset points", zorder=5)
        ax.plot(pp[k, dims[0]], pp[k, dims[1]], "o", color="red", ms=5, zorder=5)
    joints = [f(y) for y in dec.mean.numpy()]
    allp = np.concatenate(joints)
    for k, letter in enumerate("ABCDE"):
        pax = fig.add_subplot(gs[1, k], projection="3d")
        col = "tab:blue" if rel[k] < 0.5 else "0.5"
        splot.plot_pose(joints[k], data.skeleton, ax=pax, color=col, markersize=6, set_limits=False)
        splot.set_equal_3d(pax, splot.to_plot_coords(allp))
        pax.view_init(elev=12, azim=30)
        pax.set_title(f"{letter}: relative variance {rel[k]:.2f}", fontsize=9)
        pax.tick_params(labelsize=8)
        for axis in (pax.xaxis, pax.yaxis, pax.zaxis):
            axis.set_major_locator(MaxNLocator(3))
    fig.text(0.5, 0.01, "poses decoded from the root latents A-E (heading frame); grey where the relative "
             "variance exceeds 0.5: no training frame nearby, the pose is the GP's guess", ha="center", fontsize=9)
    save_figure(fig, args.out / "latent_space_walk.png", args.dpi)
    print("relative variance along the path A..E: " + ", ".join(f"{v:.2f}" for v in rel))


if __name__ == "__main__":
    main()
