"""Fit the dog motion prior to noisy, partly occluded 3D joints (a simulated keypoint network).

The story: a MANN test clip the model never saw (``mann-dog/test``; a procedural trot when the shared
data is missing) is turned into what a keypoint network might output (``estimators.simulate``, the
"default" setting of docs/evaluation.md: an unknown rotation about the vertical and shift of the whole
clip, Gaussian noise of 2 cm on camera x/y and 4 cm on depth, 5 % outliers of 10-30 cm, and in 30 % of
the frames one leg missing). ``estimators.fit_to_joints`` then finds, frame by frame, the latents of the
H-GPLVM and the rigid transform whose decoded pose best explains the visible joints, with the tree as
the prior; occluded legs are filled in by the hierarchy.

Figures:

* ``fit_noisy_joints_overlay.png`` -- three frames (one with an occluded leg): truth (black), the noisy
  input (orange, dotted; an occluded joint is absent and marked with a red cross on the truth) and the
  fit (blue, dashed), in camera space;
* ``fit_noisy_joints_error.png`` -- per-frame mean joint error of the input and of the fit against the
  truth (visible joints), and the fit's error on the occluded joints;
* ``fit_noisy_joints.gif`` -- the whole clip, truth and fit.

The model comes from ``train_dog.py`` (``--model``) when it was trained on the same frames, else it is
trained here. Run::

    python examples/fit_noisy_joints.py
    CI=1 python examples/fit_noisy_joints.py --out out/figs
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from _common import ROOT, get_dog_model, load_dog_data, parse_args, save_figure, shared_data

from estimators.dog import DogModel
from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts, simulate_network
from skeleton import dogs, gaits, read_bvh
from skeleton import plot as splot

TEST_CLIP = "D1_001_KAN01_001"


def test_motion(frames: int, fps: float):
    path = shared_data() / "mann-dog" / "test" / f"{TEST_CLIP}.bvh"
    if path.is_file():
        m = read_bvh(path)
        step = max(1, int(round(m.fps / fps)))
        return m.slice(0, frames * step, step), f"MANN test clip {TEST_CLIP}"
    m = gaits.generate(dogs.mann_skeleton(), "trot", duration=frames / fps, fps=fps, seed=123, name="trot")
    return m, "procedural trot (seed 123)"


def main() -> None:
    def extra(p):
        p.add_argument("--model", default=str(ROOT / "out" / "dog_model.safetensors"),
                       help="model saved by train_dog.py (trained here when missing or not matching)")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    frames, iters, test_frames = (150, 30, 24) if args.quick else (300, 150, 60)
    data = load_dog_data(frames=frames, fps=15.0, seed=args.seed)
    prior = get_dog_model(Path(args.model), data, iters, args.seed)
    model = DogModel(prior, data.layout, {"source": data.source})

    motion, what = test_motion(test_frames, 15.0)
    sk = motion.skeleton
    truth_world = motion.positions()
    sim = simulate_network(truth_world, point_parts(dogs.MANN_PARTS, sk.names), "default", seed=args.seed)
    fit = fit_to_joints(model, sim.joints, sim.confidence, progress=sys.stderr.isatty())
    err_in = np.linalg.norm(sim.joints - sim.truth, axis=-1)  # NaN where occluded
    err_fit = np.linalg.norm(fit.joints - sim.truth, axis=-1)
    vis, occ = ~sim.occluded, sim.occluded
    print(f"{what}: {motion.num_frames} frames at {motion.fps:g} fps, {int(occ.any(1).sum())} with an occluded leg, "
          f"{int(sim.outlier.sum())} outlier joints; fit in {fit.seconds:.1f} s")
    print(f"mean joint error, visible joints: input {100 * err_in[vis].mean():.1f} cm, "
          f"fit {100 * err_fit[vis].mean():.1f} cm")
    if occ.any():
        print(f"mean joint error, occluded joints: fit {100 * err_fit[occ].mean():.1f} cm (no input)")

    # 1. three frames
    occ_frames = np.flatnonzero(occ.any(1))
    clean = np.flatnonzero(~occ.any(1))
    t_occ = int(occ_frames[0]) if occ_frames.size else motion.num_frames // 2
    rest = [t for t in clean.tolist() if t != t_occ]
    picks = sorted([rest[0], t_occ, rest[-1]] if len(rest) >= 2 else [0, t_occ, motion.num_frames - 1])
    fig = plt.figure(figsize=(13, 4.6))
    for k, t in enumerate(picks):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        splot.plot_overlay({"true": sim.truth[t], "noisy": sim.joints[t], "fitted": fit.joints[t]}, sk,
                           occluded=occ[t], ax=ax, legend=(k == 1))
        ax.view_init(elev=15, azim=-60)
        ax.set_title(f"frame {t}: input error {100 * np.nanmean(err_in[t]):.1f} cm, "
                     f"fit {100 * err_fit[t].mean():.1f} cm", fontsize=9)
    fig.suptitle(f"{what} with simulated keypoint noise: truth, noisy input and fit (camera space, metres)")
    save_figure(fig, args.out / "fit_noisy_joints_overlay.png", args.dpi)

    # 2. errors over the clip
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    tt = np.arange(motion.num_frames) / motion.fps
    ax.plot(tt, 100 * np.nanmean(np.where(vis, err_in, np.nan), axis=1), color="tab:orange",
            label="noisy input (visible joints)")
    ax.plot(tt, 100 * np.nanmean(np.where(vis, err_fit, np.nan), axis=1), color="tab:blue",
            label="fit (visible joints)")
    if occ.any():
        occ_err = np.where(occ, err_fit, np.nan)
        rows = occ.any(1)
        ax.plot(tt[rows], 100 * np.nanmean(occ_err[rows], axis=1), "s", color="tab:red", ms=4,
                label="fit (occluded joints, filled in by the prior)")
    ax.set_xlabel("time in the clip (s)")
    ax.set_ylabel("mean joint error (cm)")
    ax.set_title(f"{what}: error against the truth per frame", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.17), ncol=2, frameon=False)
    save_figure(fig, args.out / "fit_noisy_joints_error.png", args.dpi)

    # 3. animation
    splot.animate({"true": sim.truth, "fitted": fit.joints}, sk, args.out / "fit_noisy_joints.gif",
                  fps=motion.fps, dpi=50, figsize=(4, 4), title="truth (black), fit (blue)")
    print(f"wrote {args.out / 'fit_noisy_joints.gif'}")


if __name__ == "__main__":
    main()
