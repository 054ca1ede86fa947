"""Fit footage, not lone frames: a leg hidden for a second, per-frame fitting against whole-clip fitting.

The story: the H-GPLVM of the dog is trained with GP dynamics on its latents (``dynamics=`` of
:class:`hgplvm.HGPLVM`; here on the root and the four leg nodes): within each training clip, the latents of
consecutive frames follow a learnt velocity field. A MANN test clip the model never saw (``mann-dog/test``;
a procedural trot when the shared data is missing) gets the simulated keypoint network's noise and
outliers, and its front-left leg is hidden for one second. Per-frame fitting (``fit_to_joints``) fills the
hidden leg from the other body parts alone, frame by frame; per-frame fitting with smoothing
(``sequence=True, dynamics=False, smoothness=3``, the best on training clips) and the whole-clip fit (``fit_to_joints(...,
sequence=True)``: the clip's frames jointly, a velocity and an acceleration prior on the points, a slowly
varying transform, with the settings chosen on training clips) also know how the leg moved before and
after. The whole-clip fit with the learnt dynamics switched on (``dynamics_weight=1``) is drawn too: on
the 2000-frame dog model the dynamics made the fit worse on training windows (bench/RESULTS.md), which is
why the default weight is 0.

Figures:

* ``fit_video_paw.png`` -- the hidden paw's height and forward position over time: truth, the fits; the
  hidden second shaded;
* ``fit_video_error.png`` -- per-frame error of the hidden leg's points for every fit;
* ``fit_video.gif`` -- the clip: truth (black) and the whole-clip fit (blue).

``--model``: a model bundle trained with ``hgplvm train ... --dynamics ...`` (used when it has dynamics),
else a small one is trained here. ``--completion-model``: a model file with a completion network
(:mod:`estimators.completion`), whose whole-clip fit with the hidden points completed is drawn too. Run::

    python examples/fit_video.py
    CI=1 python examples/fit_video.py --out out/figs
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from _common import ROOT, dog_spec, load_dog_data, parse_args, save_figure, shared_data

from estimators.dog import DogModel
from estimators.fitting import fit_to_joints
from estimators.simulate import point_parts, simulate_network
from hgplvm import HGPLVM
from skeleton import dogs, gaits, read_bvh
from skeleton import plot as splot

TEST_CLIP = "D1_001_KAN01_001"
HIDDEN_LEG = "front_left_leg"
LEGS = ("back_left_leg", "front_left_leg", "back_right_leg", "front_right_leg")


def test_motion(frames: int, fps: float):
    """``frames`` frames at ``fps`` of the test clip, from where the dog moves fastest (a gait, not a pause)."""
    path = shared_data() / "mann-dog" / "test" / f"{TEST_CLIP}.bvh"
    if path.is_file():
        m = read_bvh(path)
        step = max(1, int(round(m.fps / fps)))
        span = frames * step
        root = m.root_translation[:, [0, 2]]
        speed = np.linalg.norm(np.diff(root, axis=0), axis=-1)
        s = int(np.argmax(np.convolve(speed, np.ones(span), mode="valid"))) if len(speed) >= span else 0
        return m.slice(s, s + span, step), f"MANN test clip {TEST_CLIP} from {s / m.fps:.1f} s"
    m = gaits.generate(dogs.mann_skeleton(), "trot", duration=frames / fps, fps=fps, seed=123, name="trot")
    return m, "procedural trot (seed 123)"


def dynamics_model(args, fps: float) -> DogModel:
    path = Path(args.model)
    if path.is_file():
        try:
            dm = DogModel.load(path)
            if getattr(dm.prior, "dynamics", None) is not None and len(dm.prior.dynamics):
                print(f"loaded {path} (dynamics on {list(dm.prior.dynamics)})")
                return dm
            print(f"{path} has no dynamics; training a small model here")
        except (ValueError, OSError) as e:
            print(f"{path} is not a model bundle ({e}); training a small model here")
    frames, iters = (150, 30) if args.quick else (600, 150)
    data = load_dog_data(frames=frames, fps=fps, seed=args.seed)
    times = np.concatenate([np.arange(m.num_frames) / m.fps for m in data.motions])
    prior = HGPLVM(dog_spec(data.layout), data.Y, times=times, sequences=data.sequence, seed=args.seed,
                   dynamics=["root", *LEGS], lengthscale_floor=0.3)
    states = prior.fit(max_iter=iters, progress=sys.stderr.isatty())
    print(f"trained {len(states)} steps on {data.Y.shape[0]} frames ({data.source}), dynamics on "
          f"{list(prior.dynamics)}")
    return DogModel(prior, data.layout, {"source": data.source})


def main() -> None:
    def extra(p):
        p.add_argument("--model", default=str(ROOT / "out" / "dog_dynamics.safetensors"),
                       help="model bundle trained with --dynamics (trained here when missing or without)")
        p.add_argument("--completion-model", default=None,
                       help="a model file with a completion network (`hgplvm train-encoder MODEL --completion "
                            "--clips ../shared/data/mann-dog/train`): adds its whole-clip fit with the hidden "
                            "points completed (30 fps only)")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    fps = 15.0 if args.quick else 30.0
    model = dynamics_model(args, fps)
    seconds = 3.0 if args.quick else 4.0
    motion, what = test_motion(int(seconds * fps), fps)
    sk = motion.skeleton
    T = motion.num_frames
    truth_world = motion.positions(include_end_sites=True)
    pp = point_parts(dogs.MANN_PARTS, sk.names, sk.end_site_parents)
    from dataclasses import replace

    from estimators.simulate import NOISE_PRESETS

    sim = simulate_network(truth_world, pp, replace(NOISE_PRESETS["default"], occlusion_rate=0.0), seed=args.seed)
    hidden = np.zeros(T, dtype=bool)
    a = int(round((seconds / 2 - 0.5) * fps))
    hidden[a:a + int(round(fps))] = True  # one second
    leg = pp == HIDDEN_LEG
    X = sim.joints.copy()
    X[np.ix_(hidden, leg)] = np.nan
    C = np.where(np.isnan(X[..., 0]), 0.0, 1.0)
    fits = {
        "per frame": fit_to_joints(model, X, C),
        "per frame + smoothing": fit_to_joints(model, X, C, sequence=True, dynamics=False, smoothness=3.0),
        "whole clip": fit_to_joints(model, X, C, sequence=True, sequence_options={"fps": fps}),
        "whole clip, dynamics on": fit_to_joints(model, X, C, sequence=True,
                                                 sequence_options={"fps": fps, "dynamics_weight": 1.0}),
    }
    if args.completion_model and fps == 30.0:
        from estimators.completion import DEFAULT_CONFIDENCE

        fits["whole clip + completion"] = fit_to_joints(
            DogModel.load(args.completion_model), X, C, sequence=True,
            sequence_options={"fps": fps, "dynamics_weight": 0.0, "completion": DEFAULT_CONFIDENCE})
    elif args.completion_model:
        print("--completion-model: the completion network reads 30 fps clips; not with --quick")
    whole = fits["whole clip"]
    err = {name: np.linalg.norm(r.joints - sim.truth, axis=-1) for name, r in fits.items()}
    occ = np.zeros_like(C, dtype=bool)
    occ[np.ix_(hidden, leg)] = True
    for name, e in err.items():
        print(f"{name}: hidden leg {1000 * e[occ].mean():.1f} mm, visible points {1000 * e[~occ].mean():.1f} mm, "
              f"{fits[name].frames_per_second:.1f} frames/s")
    styles = {"per frame": ("--", "tab:red"), "per frame + smoothing": (":", "tab:green"),
              "whole clip": ("-", "tab:blue"), "whole clip, dynamics on": ("-.", "tab:purple"),
              "whole clip + completion": ("-", "tab:cyan")}

    # 1. the hidden paw's trajectory: the end site below the front-left leg's last joint
    paw = int(np.flatnonzero(leg)[-1])
    tt = np.arange(T) / fps
    up = np.array([0.0, 1.0, 0.0])
    # forward: the clip's mean heading in camera space (first principal direction of the root's path)
    root = sim.truth[:, 0]
    d = root - root.mean(0)
    d[:, 1] = 0
    fwd = np.linalg.svd(d, full_matrices=False)[2][0] if np.abs(d).sum() > 0 else np.array([1.0, 0, 0])
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
    def height(p: np.ndarray) -> np.ndarray:
        return p[:, paw] @ up

    def forward(p: np.ndarray) -> np.ndarray:
        return (p[:, paw] - p[:, 0]) @ fwd

    for ax, rel, label in ((axes[0], height, "height (m)"), (axes[1], forward, "forward position rel. to the root (m)")):
        ax.axvspan(tt[hidden][0], tt[hidden][-1], color="0.85", label="leg hidden")
        ax.plot(tt, rel(sim.truth), color="k", lw=2, label="truth")
        ax.plot(tt, rel(np.where(np.isnan(X), np.nan, X)), ".", color="tab:orange", ms=4, label="noisy input")
        for name, r in fits.items():
            ax.plot(tt, rel(r.joints), styles[name][0], color=styles[name][1], label=name)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8, ncol=3, loc="upper center", bbox_to_anchor=(0.5, 1.35), frameon=False)
    fig.suptitle(f"{what}: the front-left paw, hidden for 1 s", y=1.06, fontsize=10)
    save_figure(fig, args.out / "fit_video_paw.png", args.dpi)

    # 2. per-frame error of the hidden leg
    fig, ax = plt.subplots(figsize=(8, 3.4))
    ax.axvspan(tt[hidden][0], tt[hidden][-1], color="0.85", label="leg hidden")
    for name, e in err.items():
        ax.plot(tt, 1000 * e[:, leg].mean(1), styles[name][0], color=styles[name][1],
                label=f"{name} ({1000 * e[occ].mean():.0f} mm while hidden)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("front-left leg error (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, args.out / "fit_video_error.png", args.dpi)

    # 3. animation
    J = sk.num_joints
    splot.animate({"true": sim.truth[:, :J], "fitted": whole.joints[:, :J]}, sk, args.out / "fit_video.gif",
                  fps=fps, dpi=50, figsize=(4, 4), title="truth (black), whole-clip fit (blue)")
    print(f"wrote {args.out / 'fit_video.gif'}")


if __name__ == "__main__":
    main()
