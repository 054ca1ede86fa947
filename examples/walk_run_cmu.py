"""Lawrence & Moore's walk/run hierarchy (ICML 2007) on CMU subject 35, beside the original result.

The H-GPLVM toolbox's demo ``demWalkRun1`` trained one body-part tree on 55 frames -- 21 of a run and
34 of a walk -- with two roots: a "run" root over the run frames and a "walk" root over the walk frames,
both above the same parts. Its trained model is stored in ``../shared/data/cmu/demWalkRun1.mat``
(each leaf's training data, the tree and the 2-D latents of all 10 nodes). This example

1. finds those 55 frames in ``cmu35WalkJog.mat`` by matching the leaves' stored data (every frame
   matches one row: walk = CMU 35_01 frames 52, 56, ..., 184 at 120 fps = rows 13-46; run = rows
   1965-1985, 21 consecutive frames of another trial of the same set, 30 fps);
2. builds the same tree with :class:`hgplvm.TreeSpec` (two roots with ``rows``) and the same per-leaf
   data, and trains it;
3. draws our latent spaces beside the toolbox's (``walk_run_compare.png``) and the tree with a pose
   decoded from the walk root (``walk_run_tree.png``), and prints per node how similar the two layouts
   are (Procrustes disparity after the best rotation, reflection, scale and shift: 0 = same shape, 1 =
   unrelated) and how well walk and run frames separate (leave-one-out 1-nearest-neighbour accuracy).

What is the same: the frames, the tree (leaves ``right_leg``, ``left_leg``, ``right_arm``, ``head``,
``left_arm``, ``abdomen``; ``legs`` over the two legs; ``upper_body`` over the arms and the head; ``run``
and ``walk`` roots over ``abdomen``, ``legs`` and ``upper_body``), 2-D latents everywhere, and each
leaf's channels as the toolbox chose them. Those overlap (the root's height is in every leaf, the
lower neck in ``head`` and ``abdomen``, the clavicles in the arms and ``abdomen``), so our data matrix
holds a copy of a shared channel for each leaf that uses it, and each column is standardised (the
toolbox's ``scale``).

What differs, so the layouts can only be compared up to such details:
* the toolbox's stored copy of the run frames has every angle beyond +-90 degrees folded to
  ``sign(v) 180 - v`` (93 values: knee, elbow and upper-arm angles of the run); a knee bent 113 degrees
  is stored as 67. We train on CMU's angles; ``--toolbox-data`` trains on the folded copy instead (its
  layouts are not closer to the toolbox's: the script prints the table either way);
* the toolbox zeroed the root's horizontal translation; channels that are constant over the 55 frames
  (those two and, e.g., the clavicles here) are dropped rather than modelled as constant columns;
* its kernels are RBF + bias + white noise with one inverse width; ours are ARD RBF + noise;
* its roots have a periodic GP over time ("gpTimeDynamics", rbfperiodic kernel, one gait cycle); ours
  have the non-periodic ``gp_time`` prior (RBF over time stamps at 30 fps), the closest hgplvm offers;
* its optimiser is scaled conjugate gradients from its own initialisation; ours L-BFGS from PCA.

Run::

    python examples/walk_run_cmu.py                  # 400 steps
    CI=1 python examples/walk_run_cmu.py --out out/figs    # 40 steps

CMU data: "The data used in this project was obtained from mocap.cs.cmu.edu. The database was created
with funding from NSF EIA-0196217." demWalkRun1.mat: SheffieldML/hgplvm (BSD-3).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import scipy.io
import torch
from _common import parse_args, save_figure, shared_data
from matplotlib.lines import Line2D
from scipy.spatial import procrustes

from hgplvm import HGPLVM, TreeSpec
from hgplvm import plot as hplot
from skeleton import read_asf_amc
from skeleton.asf_amc import read_asf

#: The toolbox's nodes (0-based index in demWalkRun1.mat) and our names for them. Leaves are named after
#: the bones of their channels, which main() checks.
NODE_NAMES = ("right_leg", "left_leg", "right_arm", "head", "left_arm", "legs", "abdomen", "upper_body",
              "run", "walk")
LEAF_BONES = {"right_leg": "rfemur", "left_leg": "lfemur", "right_arm": "rhumerus", "head": "head",
              "left_arm": "lhumerus", "abdomen": "lowerback"}


def load_reference(path: Path):
    d = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    m = d["model"]
    tree = []
    for i, t in enumerate(m.tree):
        children = [int(c) - 1 for c in np.atleast_1d(t.children)]
        features = [int(f) - 1 for f in np.atleast_1d(t.featureInd)]
        rows = [int(r) - 1 for r in np.atleast_1d(t.dataInd)]
        tree.append({"index": i, "children": children, "features": features, "rows": rows,
                     "X": np.asarray(m.node[i].X, dtype=np.float64), "y": np.asarray(m.node[i].y, dtype=np.float64)})
    return tree


def fold(v: np.ndarray) -> np.ndarray:
    """What the toolbox's stored data did to angles beyond +-90 degrees: ``v -> sign(v) 180 - v``."""
    return np.where(np.abs(v) > 90.0, np.sign(v) * 180.0 - v, v)


def find_frames(tree, Y62: np.ndarray) -> tuple[np.ndarray, int]:
    """Row of ``Y62`` of each of the 55 training frames, matched on the abdomen leaf's channels (which
    include the root rotation) except the toolbox's zeroed horizontal translation; then every leaf's
    stored data is checked against those rows. Returns the rows and the number of folded values."""
    leaves = [t for t in tree if not t["children"]]
    widest = max(leaves, key=lambda t: len(t["features"]))
    cols = [c for c in widest["features"] if c not in (0, 2)]
    ref = widest["y"][:, [widest["features"].index(c) for c in cols]]
    rows = []
    for r in range(ref.shape[0]):
        err = np.abs(fold(Y62[:, cols]) - ref[r]).max(1)
        k = int(err.argmin())
        if err[k] > 1e-6:
            raise RuntimeError(f"training frame {r} of demWalkRun1.mat is not in cmu35WalkJog.mat (error {err[k]:.3g})")
        rows.append(k)
    rows = np.array(rows)
    folded = 0
    for t in leaves:
        mine = Y62[rows][:, t["features"]].copy()
        for c in (0, 2):
            if c in t["features"]:
                mine[:, t["features"].index(c)] = 0.0
        if np.abs(fold(mine) - t["y"]).max() > 1e-6:
            raise RuntimeError(f"node {t['index']}: its stored data differs from the matched frames")
        folded += int((np.abs(mine - t["y"]) > 1e-6).sum())
    return rows, folded


def build(tree, Y62: np.ndarray, rows: np.ndarray, labels: tuple[str, ...], toolbox_data: bool):
    """Our data matrix (a column per leaf channel, constant ones dropped) and our spec of the same tree."""
    data = Y62[rows].copy()
    data[:, [0, 2]] = 0.0  # as in the toolbox
    if toolbox_data:
        data = fold(data)
    cols: list[np.ndarray] = []
    channel: list[int] = []  # which of the 62 channels each of our columns is
    nodes = []
    start = 0
    for t in tree:
        name = NODE_NAMES[t["index"]]
        if t["children"]:
            node = {"name": name, "latent_dim": 2, "children": [NODE_NAMES[c] for c in t["children"]]}
            if t["rows"]:
                node["rows"] = t["rows"]
            nodes.append(node)
            continue
        bones = {labels[c].split(".")[0] for c in t["features"]}
        if LEAF_BONES[name] not in bones:
            raise RuntimeError(f"node {t['index']} ({name}) has channels of {sorted(bones)}")
        keep = [c for c in t["features"] if data[:, c].std() > 1e-9]
        cols.append(data[:, keep])
        channel += keep
        nodes.append({"name": name, "latent_dim": 2, "columns": [[start, start + len(keep)]]})
        start += len(keep)
    spec = TreeSpec.from_dict({"nodes": nodes, "root_prior": "gp_time"})
    return np.concatenate(cols, axis=1), np.array(channel), spec, data


def separation(X: np.ndarray, is_walk: np.ndarray) -> float:
    """Leave-one-out 1-nearest-neighbour accuracy of walk vs run in a latent space."""
    d = ((X[:, None] - X[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    return float((is_walk[d.argmin(1)] == is_walk).mean())


def cmu_pose_fn(asf_path: Path, channel: np.ndarray, constant: np.ndarray):
    """``f(columns (D,)) -> joints (J, 3)`` metres: our columns back to the 62 AMC channels (a shared
    channel: the mean of its copies; a dropped one: its constant value), then the ASF/AMC reader."""
    asf = read_asf(asf_path)

    def f(cols: np.ndarray) -> np.ndarray:
        v = constant.copy()
        for c in np.unique(channel):
            v[c] = cols[channel == c].mean()
        lines = [":FULLY-SPECIFIED", ":DEGREES", "1", "root " + " ".join(f"{x:.6f}" for x in v[:6])]
        k = len(asf.root_order)
        for b, dof in zip(asf.bones, asf.dof, strict=True):
            if dof:
                lines.append(b + " " + " ".join(f"{x:.6f}" for x in v[k:k + len(dof)]))
                k += len(dof)
        with tempfile.TemporaryDirectory() as tmp:
            amc = Path(tmp) / "pose.amc"
            amc.write_text("\n".join(lines) + "\n")
            motion = read_asf_amc(asf_path, amc)
        return motion.positions()[0]

    return f


def main() -> None:
    def extra(p):
        p.add_argument("--toolbox-data", action="store_true",
                       help="train on the toolbox's copy of the frames (angles beyond 90 degrees folded)")

    args = parse_args(__doc__.splitlines()[0], extra=extra)
    iters = 40 if args.quick else 400
    cmu = shared_data() / "cmu"
    tree = load_reference(cmu / "demWalkRun1.mat")
    mat = scipy.io.loadmat(cmu / "cmu35WalkJog.mat")
    Y62 = np.asarray(mat["Y"], dtype=np.float64)
    trial = np.asarray(mat["lbls"]).argmax(1)
    labels = read_asf(cmu / "35.asf").channel_labels
    rows, folded = find_frames(tree, Y62)
    run_rows, walk_rows = rows[tree[8]["rows"]], rows[tree[9]["rows"]]
    print(f"run frames: cmu35WalkJog rows {run_rows.min()}-{run_rows.max()} (trial column {trial[run_rows[0]]}); "
          f"walk frames: rows {walk_rows.min()}-{walk_rows.max()} (= 35_01.amc frames "
          f"{4 * walk_rows.min()}..{4 * walk_rows.max()} step 4)")
    print(f"{folded} values of the toolbox's stored leaf data differ from CMU's: angles beyond +-90 degrees "
          f"folded to sign(v) 180 - v (knees, elbows, upper arms in the run); training on "
          f"{'the folded copy' if args.toolbox_data else 'the CMU angles'}")
    Y, channel, spec, data = build(tree, Y62, rows, labels, args.toolbox_data)
    print(f"our data: {Y.shape[0]} frames x {Y.shape[1]} columns ({len(np.unique(channel))} distinct channels)")
    is_walk = np.zeros(len(rows), dtype=bool)
    is_walk[tree[9]["rows"]] = True
    seq = is_walk.astype(int)
    times = np.concatenate([np.arange(len(tree[8]["rows"])), np.arange(len(tree[9]["rows"]))]) / 30.0
    model = HGPLVM(spec, Y, times=times, sequences=seq, scaling="column", seed=args.seed)
    states = model.fit(max_iter=iters, progress=sys.stderr.isatty())
    print(f"trained {len(states)} steps ({states[-1].status}); log joint {states[-1].objective:.1f} total")
    print(model.summary())

    # --- comparison table
    gait = np.where(is_walk, "walk", "run")
    order = ["run", "walk", "legs", "upper_body", "abdomen", "left_leg", "right_leg", "left_arm", "head",
             "right_arm"]
    print(f"{'node':<12}{'Procrustes disparity':>22}{'walk/run 1-NN (ours)':>22}{'(toolbox)':>11}")
    stats = {}
    for name in order:
        i = NODE_NAMES.index(name)
        ref = tree[i]["X"]
        ours = model.nodes[name].X.detach().numpy()
        disp = procrustes(ref, ours)[2]
        if spec[name].rows is None:
            s_ours, s_ref = separation(ours, is_walk), separation(ref, is_walk)
        else:
            s_ours = s_ref = float("nan")  # a root holds only one gait
        stats[name] = (disp, s_ours, s_ref)
        print(f"{name:<12}{disp:>22.3f}{s_ours:>22.2f}{s_ref:>11.2f}")

    # --- figure 1: side by side
    fig, axs = plt.subplots(2, len(order), figsize=(2.3 * len(order), 5.2), layout="constrained")
    colours = {"run": "tab:red", "walk": "tab:blue"}
    for k, name in enumerate(order):
        i = NODE_NAMES.index(name)
        ref = tree[i]["X"]
        ours = model.nodes[name].X.detach().numpy()
        r = np.asarray(spec[name].rows) if spec[name].rows is not None else np.arange(len(rows))
        g = gait[r]
        # ours aligned onto theirs (rotation/reflection, scale, shift) for the eye
        m1, m2, _ = procrustes(ref, ours)
        for row, pts, who in ((0, m1, "toolbox"), (1, m2, "ours (aligned)")):
            ax = axs[row, k]
            for gname in ("run", "walk"):
                sel = g == gname
                if sel.any():
                    ax.plot(pts[sel, 0], pts[sel, 1], "-o", ms=2.5, lw=0.7, color=colours[gname], label=gname)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_aspect("equal", adjustable="datalim")
            disp, s_o, s_r = stats[name]
            if row == 0:
                sub = "" if np.isnan(s_r) else f"\nwalk/run 1-NN {s_r:.2f}"
                ax.set_title(f"{name}{sub}", fontsize=9)
            else:
                sub = "" if np.isnan(s_o) else f", 1-NN {s_o:.2f}"
                ax.set_title(f"disparity {disp:.2f}{sub}", fontsize=8)
            if k == 0:
                ax.set_ylabel(who)
    fig.legend([Line2D([], [], color=c, marker="o", ms=3, lw=0.7) for c in colours.values()], list(colours),
               loc="outside lower center", ncol=2, fontsize=8, title="frames (joined in time order)",
               title_fontsize=8)
    fig.suptitle("walk/run H-GPLVM on CMU 35: latent layouts of the toolbox's trained model (top) and ours "
                 "(bottom, Procrustes-aligned onto the top); 1-NN = walk/run leave-one-out accuracy",
                 fontsize=10)
    save_figure(fig, args.out / "walk_run_compare.png", args.dpi)

    # --- figure 2: our tree with a pose decoded from the walk root
    constant = data[0].copy()
    f = cmu_pose_fn(cmu / "35.asf", channel, constant)
    sk_parents = read_asf_amc(cmu / "35.asf", cmu / "35_01.amc").skeleton.parents
    with torch.no_grad():
        Xw = model.nodes["walk"].X
    fig = hplot.plot_tree(model, labels=gait, label_name="gait", palette=colours, sequences=seq, root="walk", root_latent=Xw[5],
                          pose_fn=f, parents=sk_parents, pose_view=(10.0, 65.0),
                          suptitle="our walk/run H-GPLVM (CMU 35, 55 frames): the red star is the walk root's "
                                   "latent of walk frame 5 decoded down the tree")
    save_figure(fig, args.out / "walk_run_tree.png", args.dpi)


if __name__ == "__main__":
    main()
