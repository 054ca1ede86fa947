"""Train the dog motion prior: RGBD-Dog's nine-node H-GPLVM on MANN dog locomotion.

The story: read three MANN clips (walk, trot, canter of one dog; procedural gaits when the shared data is
missing), turn each frame into feature columns grouped by body part (``skeleton.features``: root height,
root orientation relative to the heading and every joint's local rotation in the 6-D form), and train the
tree of RGBD-Dog's Figure 14 by joint MAP (L-BFGS)::

    root (q=3) -- tail, legs (q=3) -- 4 legs, spine, head          (leaves q=2)

Then look at what was learnt:

* ``train_dog_objective.png`` -- the log joint per frame against the optimiser step;
* ``train_dog_tree.png`` -- every node's latent space laid out as the tree, with the pose decoded from
  one root latent (the red star in every panel is where that latent lands in each node);
* ``train_dog_reconstruction.gif`` -- a training clip (black) and the same frames decoded from their
  root latents alone (blue), in the heading frame (horizontal position and heading removed).

The model is saved to ``out/dog_model.safetensors`` (``--model``) for ``latent_space.py``.

Run::

    python examples/train_dog.py                # full: 300 frames, 150 steps (a few minutes)
    CI=1 python examples/train_dog.py --out out/figs   # cut: 150 frames, 30 steps
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from _common import ROOT, load_dog_data, parse_args, pose_fn, save_figure, train_dog

from hgplvm import plot as hplot
from skeleton import plot as splot


def main() -> None:
    def extra(p):
        p.add_argument("--model", default=str(ROOT / "out" / "dog_model.safetensors"), help="where to save the model")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    frames, iters = (150, 30) if args.quick else (300, 150)
    data = load_dog_data(frames=frames, fps=15.0, seed=args.seed)
    print(f"{data.source} data: {data.Y.shape[0]} frames x {data.Y.shape[1]} feature columns from "
          f"{len(data.motions)} clips: {', '.join(m.name for m in data.motions)}")
    model, states, secs = train_dog(data, max_iter=iters, seed=args.seed, progress=sys.stderr.isatty())
    print(f"trained {len(states)} steps in {secs:.1f} s, stopped: {states[-1].status}")
    print(model.summary())
    model.save(args.model)
    print(f"saved {args.model}")

    ax = hplot.plot_objective(states)
    ax.set_title(f"dog H-GPLVM, {data.Y.shape[0]} {data.source} frames: log joint per frame\n"
                 f"(stopped: {states[-1].status} after {len(states)} steps, {secs:.0f} s)", fontsize=9)
    save_figure(ax.figure, args.out / "train_dog_objective.png", args.dpi)

    # the tree, decoded from a trot frame
    X = model.nodes["root"].X.detach()
    pick = int(np.flatnonzero(data.sequence == 1)[len(np.flatnonzero(data.sequence == 1)) // 2])
    fig = hplot.plot_tree(model, labels=data.clip, label_name="MANN clip" if data.source == "MANN" else "gait",
                          root_latent=X[pick], pose_fn=pose_fn(data.layout), parents=data.skeleton.parents,
                          suptitle=f"dog H-GPLVM latent spaces ({data.Y.shape[0]} frames); red star: one root "
                                   f"latent (frame {pick}) decoded down the tree")
    save_figure(fig, args.out / "train_dog_tree.png", args.dpi)

    # reconstruction of one clip from its root latents (heading frame)
    idx = np.flatnonzero(data.sequence == 0)[: 16 if args.quick else 60]
    f = pose_fn(data.layout)
    with torch.no_grad():
        dec = model.decode(X[idx]).mean.numpy()
    true = np.stack([f(y) for y in data.Y[idx]])
    fitted = np.stack([f(y) for y in dec])
    err = np.linalg.norm(true - fitted, axis=-1).mean()
    print(f"reconstruction of {len(idx)} training frames from their root latents: mean joint error "
          f"{100 * err:.1f} cm")
    splot.animate({"data": true, "decoded from root latent": fitted}, data.skeleton,
                  args.out / "train_dog_reconstruction.gif", fps=15, dpi=50, figsize=(4, 4),
                  styles={"data": {"color": "black"}, "decoded from root latent": {"color": "tab:blue"}},
                  title=data.motions[0].name)
    print(f"wrote {args.out / 'train_dog_reconstruction.gif'}")


if __name__ == "__main__":
    main()
