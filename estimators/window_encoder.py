"""The dog window encoder: a clip's noisy joints in the frames around a frame -> that frame's latents.

The per-frame dog encoder (:mod:`estimators.dog_encoder`) reads one frame; a hidden leg is then guessed from
the rest of that frame alone. Over a clip the frames around a hidden leg say far more: the leg was seen
before the gap and is seen after it, and the body's motion says which phase of the gait it is in. The window
encoder reads the frames at ``offsets`` around the predicted one (frames at ``fps``; a frame outside the clip
is absent), each expressed in the *centre* frame's canonical frame (the per-frame encoder's robust
closed-form yaw-and-translation alignment of the template to the centre frame's visible points), so that
the body's motion around the centre is kept; it predicts the same outputs as the per-frame encoder (every
node's latent and the feature residual) and the pose is decoded the same way.

Training (:func:`train_window_encoder`) starts from the model's per-frame encoder (the network's first
layer widened: the centre frame's inputs keep its weights, the other frames' start at zero, so that the
untrained window encoder *is* the per-frame one) and continues the per-frame encoder's stage 2 (the decoded
pose, :func:`estimators.dog_encoder.pose_loss`) on windows of the training clips through the sequence
protocol's simulation (:func:`estimators.evaluate_sequence.simulate_sequence`: per-frame noise and outliers,
a leg hidden for 0.3-1.5 s about 30 % of the time), ``draws`` passes over every clip in 4 s chunks at random
phases. No test clip is involved.

Use: ``fit_to_joints(..., init="window_encoder", refine=K)`` (rows are consecutive frames of one clip at
the encoder's ``fps``), the whole-clip fit's start (``SequenceOptions(start="window_encoder")``), and the
targets of hidden leaves over time (:class:`WindowEncoderTargets`, a ``SequenceOptions.hidden_prior``).
Stored in the model file as the encoder ``"dog_window"`` beside the per-frame one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from hgplvm.encoder import LatentEncoder, attach_encoder, get_encoder, train_encoder

from .dog_encoder import POSE_METRICS, DogEncoder, dog_encoder, pose_loss, template_alignments
from .simulate import point_parts
from .weights import fitting_weights

__all__ = ["WindowEncoder", "WindowTrainOptions", "WINDOW_ENCODER_NAME", "DEFAULT_OFFSETS", "window_encoder",
           "train_window_encoder", "WindowEncoderTargets", "window_inputs"]

#: Name of the window encoder in a model file.
WINDOW_ENCODER_NAME = "dog_window"
_KIND = "dog_joints_window"
#: Frames (at 30 fps) the window encoder reads around the predicted one: +-1 s, denser near the centre.
DEFAULT_OFFSETS = (-30, -21, -15, -10, -6, -3, -1, 0, 1, 3, 6, 10, 15, 21, 30)


class WindowEncoder:
    """A trained window encoder bound to its model (module docstring).

    Parameters
    ----------
    net
        The :class:`~hgplvm.encoder.LatentEncoder` (kind ``"dog_joints_window"``).
    """

    def __init__(self, net: LatentEncoder) -> None:
        if net.kind != _KIND:
            raise ValueError(f"not a dog window encoder (kind {net.kind!r})")
        self.net = net
        self.num_points = int(net.extra["num_points"])
        self.template = torch.tensor(net.extra["template"], dtype=torch.float64)
        self.offsets = torch.tensor([int(o) for o in net.extra["offsets"]], dtype=torch.int64)
        self.fps = float(net.extra["fps"])

    @property
    def heads(self) -> int:
        return self.net.heads

    def alignments(self, a: torch.Tensor, w: torch.Tensor, u: torch.Tensor, U: torch.Tensor, sigma: torch.Tensor,
                   loss: str = "huber", c: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Each frame's template -> camera rotation (T, 3, 3) and translation (T, 3)
        (:func:`~estimators.dog_encoder.template_alignments`, as the per-frame encoder's)."""
        return template_alignments(self.template, a, w, u, U, sigma, loss, c)

    def windows(self, a: torch.Tensor, visible: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                frames: torch.Tensor, segment: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's inputs and mask of ``frames`` (:func:`window_inputs` with this encoder's offsets)."""
        return window_inputs(self.offsets, self.num_points, a, visible, R, t, frames, segment)

    def clip_heads(self, a: torch.Tensor, w: torch.Tensor, frames: torch.Tensor, u: torch.Tensor, U: torch.Tensor,
                   sigma: torch.Tensor, loss: str = "huber", c: float = 4.0) -> dict[str, torch.Tensor]:
        """Every head's outputs (B, K, q) at ``frames`` of a clip ``a`` (T, P, 3), weights ``w`` (T, P)."""
        a, w = a.double(), w.double()
        R, t = self.alignments(a, w, u.double(), U.double(), sigma.double(), loss, c)
        x, m = self.windows(a, w > 0, R, t, frames)
        with torch.no_grad():
            flat = self.net.forward_heads(x.float(), m).to(a.dtype)
        return dict(zip([n for n, _ in self.net.outputs], torch.split(flat, [q for _, q in self.net.outputs], -1),
                        strict=True))


def window_inputs(offsets: torch.Tensor, num_points: int, a: torch.Tensor, visible: torch.Tensor, R: torch.Tensor,
                  t: torch.Tensor, frames: torch.Tensor, segment: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """A window network's inputs (B, O * N * 3) and mask of ``frames`` (B,) of a clip: points ``a`` (T, P, 3)
    (any value where not ``visible`` (T, P); P <= N = ``num_points``, the rest absent), each frame's alignment
    ``R``, ``t`` (template -> camera); the frames at ``offsets`` (O,) around each, expressed in its canonical
    frame (``R^T (a - t)``). ``segment`` (T,) ids: a neighbour in another segment (a training chunk) is
    absent, as is one outside the clip."""
    T, P = visible.shape
    O = offsets.numel()
    j = frames[:, None] + offsets[None]
    present = (j >= 0) & (j < T)
    jc = j.clamp(0, T - 1)
    if segment is not None:
        present &= segment[jc] == segment[frames][:, None]
    Ri, ti = R[frames].to(a.dtype), t[frames].to(a.dtype)
    x = torch.einsum("bopk,bkj->bopj", a[jc] - ti[:, None, None], Ri)
    vis = visible[jc] & present[..., None]
    if P < num_points:
        x = torch.cat([x, x.new_zeros(x.shape[0], O, num_points - P, 3)], 2)
        vis = torch.cat([vis, vis.new_zeros(vis.shape[0], O, num_points - P)], 2)
    x = torch.where(vis[..., None], x, torch.zeros((), dtype=x.dtype))
    B = frames.numel()
    return x.reshape(B, -1), vis[..., None].expand(B, O, num_points, 3).reshape(B, -1)


def window_encoder(model: Any) -> WindowEncoder | None:
    """The window encoder of a :class:`~estimators.dog.DogModel` (or its prior), or None."""
    prior = getattr(model, "prior", model)
    net = get_encoder(prior, WINDOW_ENCODER_NAME) if hasattr(prior, "nodes") else None
    return None if net is None else WindowEncoder(net)


@dataclass(frozen=True)
class WindowTrainOptions:
    """How :func:`train_window_encoder` trains.

    Attributes
    ----------
    offsets
        Frames (at ``fps``) read around the predicted one; must contain 0.
    fps
        The clips' frame rate for the encoder (training clips are resampled to it by an integer step).
    draws
        Passes of the simulation over every training clip (4 s chunks at random phases).
    steps, batch, lr
        Adam steps, batch size and learning rate (cosine decay) of the decoded-pose loss.
    residual_prior, pose_metric
        :func:`~estimators.dog_encoder.pose_loss`'s (as :class:`~estimators.dog_encoder.EncoderTrainOptions`).
    drop_sites
        The fraction of chunks that lose their end sites (inputs without them; as the per-frame encoder's
        training samples).
    seed
        Seed of the simulation and of the sampling.
    """

    offsets: Sequence[int] = DEFAULT_OFFSETS
    fps: float = 30.0
    draws: int = 8
    steps: int = 8000
    batch: int = 128
    lr: float = 1e-3
    residual_prior: float = 0.3
    pose_metric: str = "squared"
    drop_sites: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        offs = [int(o) for o in self.offsets]
        if 0 not in offs or len(set(offs)) != len(offs):
            raise ValueError(f"WindowTrainOptions.offsets must be distinct and contain 0, got {list(self.offsets)}")
        for name in ("draws", "steps", "batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"WindowTrainOptions.{name} must be >= 1, got {getattr(self, name)!r}")
        if not (math.isfinite(self.fps) and self.fps > 0 and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError("WindowTrainOptions: fps and lr must be positive")
        if self.pose_metric not in POSE_METRICS:
            raise ValueError(f"WindowTrainOptions.pose_metric must be one of {POSE_METRICS}, got {self.pose_metric!r}")
        if not (math.isfinite(self.residual_prior) and self.residual_prior >= 0):
            raise ValueError(f"WindowTrainOptions.residual_prior must be finite and >= 0, got {self.residual_prior!r}")
        if not 0 <= self.drop_sites <= 1:
            raise ValueError(f"WindowTrainOptions.drop_sites must be in [0, 1], got {self.drop_sites!r}")


def _widened(frame: DogEncoder, offsets: Sequence[int], fps: float) -> LatentEncoder:
    """A window network equal to the per-frame ``frame``'s: the centre frame's inputs keep its first layer's
    weights, the other frames' are zero (so are their mask indicators')."""
    src = frame.net
    O, F1 = len(offsets), src.num_inputs
    c = list(offsets).index(0)
    extra = {k: v for k, v in src.extra.items() if k in ("num_points", "template", "noise")}
    extra.update({"offsets": [int(o) for o in offsets], "fps": float(fps)})
    net = LatentEncoder(O * F1, src.outputs, src.hidden, kind=_KIND, extra=extra, heads=src.heads)
    with torch.no_grad():
        net.net.load_state_dict({k: v for k, v in src.net.state_dict().items() if not k.startswith("0.")},
                                strict=False)
        first, old = net.net[0], src.net[0]
        assert isinstance(first, torch.nn.Linear) and isinstance(old, torch.nn.Linear)
        first.weight.zero_()
        first.weight[:, c * F1:(c + 1) * F1] = old.weight[:, :F1]
        first.weight[:, O * F1 + c * F1:O * F1 + (c + 1) * F1] = old.weight[:, F1:]
        first.bias.copy_(old.bias)
        net.in_mean.copy_(src.in_mean.repeat(O))
        net.in_scale.copy_(src.in_scale.repeat(O))
        net.out_mean.copy_(src.out_mean)
        net.out_scale.copy_(src.out_scale)
    return net


class _Chunks:
    """Simulated chunks of the training clips (:func:`_simulate_chunks`'s joints ``X``, weights ``W``, truth
    ``G``, chunk ids ``seg``) as a window network's training data: points (N, P, 3) (0 where missing),
    visibility (N, P), truth, chunk ids and each frame's alignment (R, t) of ``template``."""

    def __init__(self, template: torch.Tensor, X: np.ndarray, W: np.ndarray, G: np.ndarray, seg: np.ndarray) -> None:
        from .alignment import up_rotation

        u = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        U, sigma = up_rotation(u), torch.full((3,), 0.015, dtype=torch.float64)
        Rs, ts = [], []
        for s in range(0, X.shape[0], 8192):
            R, t = template_alignments(template, torch.as_tensor(np.nan_to_num(X[s:s + 8192])),
                                       torch.as_tensor(W[s:s + 8192]), u, U, sigma)
            Rs.append(R)
            ts.append(t)
        self.X = torch.as_tensor(np.nan_to_num(X)).float()
        self.vis = torch.as_tensor(W > 0)
        self.G = torch.as_tensor(G).float()
        self.seg = torch.as_tensor(seg)
        self.R, self.t = torch.cat(Rs).float(), torch.cat(ts).float()

    def sample(self, offsets: torch.Tensor, num_points: int, idx: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The window inputs and mask (:func:`window_inputs`) of frames ``idx`` and their canonical truth."""
        x, m = window_inputs(offsets, num_points, self.X, self.vis, self.R, self.t, idx, self.seg)
        return x, m, (self.G[idx] - self.t[idx][:, None]) @ self.R[idx]


def _simulate_chunks(dm: Any, motions: Sequence[Any], o: Any, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``o.draws`` passes of the sequence protocol's simulation over every clip at ``o.fps`` in 4 s chunks
    at random phases (``o.drop_sites`` of the chunks without end sites): joints (N, P, 3) with NaN,
    fitting weights (N, P), truth (N, P, 3) and chunk ids (N,)."""
    from .evaluate_sequence import SequenceProtocol, simulate_sequence

    sk = dm.skeleton
    pp = point_parts(dm.layout.parts, sk.names, sk.end_site_parents)
    proto = SequenceProtocol(fps=o.fps)
    n = int(round(proto.window_seconds * o.fps))
    Xs, Ws, Gs, Ss = [], [], [], []
    seg = 0
    for _ in range(o.draws):
        for m in motions:
            step = max(1, int(round(m.fps / o.fps)))
            if abs(m.fps / step - o.fps) > 1e-3 * o.fps:
                raise ValueError(f"clip {m.name!r} at {m.fps:g} fps cannot be resampled to {o.fps:g} fps by a step")
            pos = m.subsample(step).positions(include_end_sites=True)
            s0 = int(rng.integers(n))
            bounds = [0] + list(range(s0, pos.shape[0], n)) + [pos.shape[0]]
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                if b - a < 2:
                    continue
                sim = simulate_sequence(pos[a:b], pp, proto, seed=rng)
                X, C = sim.joints.copy(), sim.confidence.copy()
                if rng.random() < o.drop_sites:
                    X[:, sk.num_joints:] = np.nan
                    C[:, sk.num_joints:] = 0.0
                Xs.append(X)
                Ws.append(fitting_weights(X, sk, C))
                Gs.append(sim.truth)
                Ss.append(np.full(b - a, seg))
                seg += 1
    return np.concatenate(Xs), np.concatenate(Ws), np.concatenate(Gs), np.concatenate(Ss)


def train_window_encoder(dm: Any, motions: Sequence[Any], options: WindowTrainOptions | None = None, *,
                         attach: bool = True, progress: bool = False, **fields: Any
                         ) -> tuple[WindowEncoder, dict[str, Any]]:
    """Train the window encoder of ``dm`` on the training clips ``motions`` (module docstring), from its
    per-frame dog encoder (``hgplvm train-encoder`` first). ``**fields`` replace those of ``options``.
    Returns (WindowEncoder, record) with ``record["seconds"]`` the training time (simulation included)."""
    bad = sorted(set(fields) - set(WindowTrainOptions.__dataclass_fields__))
    if bad:
        raise TypeError(f"train_window_encoder() got unexpected keyword arguments {bad}")
    o = replace(options or WindowTrainOptions(), **fields)
    frame = dog_encoder(dm)
    if frame is None:
        raise ValueError("a window encoder starts from the model's per-frame dog encoder: train that first "
                         "(`hgplvm train-encoder MODEL`)")
    if not motions:
        raise ValueError("train_window_encoder needs training clips (motions)")
    t0 = time.perf_counter()
    rng = np.random.default_rng(o.seed)
    torch.manual_seed(o.seed)
    net = _widened(frame, o.offsets, o.fps)
    enc = WindowEncoder(net)
    X, W, G, S = _simulate_chunks(dm, motions, o, rng)
    data = _Chunks(enc.template, X, W, G, S)
    sim_seconds = time.perf_counter() - t0
    N, P = data.vis.shape
    names = [n for n, _ in net.outputs]

    def sample(g: np.random.Generator, b: int):
        return data.sample(enc.offsets, enc.num_points, torch.as_tensor(g.integers(0, N, b)))

    u = torch.tensor([0.0, 1.0, 0.0])
    rec = train_encoder(net, sample, steps=o.steps, batch=o.batch, lr=o.lr, seed=rng, normalise=False,
                        loss=pose_loss(dm, names, P, u, o.residual_prior, o.pose_metric), progress=progress,
                        desc="window encoder")
    rec.update({"seconds": time.perf_counter() - t0, "simulation_seconds": sim_seconds, "frames": int(N),
                "draws": o.draws, "offsets": [int(v) for v in o.offsets], "fps": o.fps,
                "residual_prior": o.residual_prior, "pose_metric": o.pose_metric,
                "clips": len(motions)})
    net.extra["training"] = {k: rec[k] for k in ("seconds", "steps", "frames", "draws", "residual_prior",
                                                 "pose_metric")}
    if attach:
        attach_encoder(dm.prior, net, WINDOW_ENCODER_NAME)
    return enc, rec


class WindowEncoderTargets:
    """Targets for hidden leaves over time from the model's window encoder, for the whole-clip fit
    (``SequenceOptions(hidden_prior=WindowEncoderTargets())``; the hooks of
    :class:`~estimators.temporal_prior.HiddenLeafPrior`, whose particle conditional it replaces).

    The window encoder's decoded features of the clip (from the observations alone, before any fit) give
    each hidden leaf's target columns at its hidden frames; then as ``HiddenLeafPrior(mode="penalty")``:
    the windows' objective adds ``0.5 * weight * sum_d ((f_d(z) - mu_d) / s_d)^2`` (``s_d`` the model's
    column scale), and after the windows the hidden columns move ``replace_fraction`` of the way to the
    targets through the feature residual.
    """

    def __init__(self, *, weight: float = 10.0, replace_fraction: float = 0.5) -> None:
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight > 0):
            raise ValueError(f"weight must be a positive number, got {weight!r}")
        if not (isinstance(replace_fraction, (int, float)) and 0.0 <= replace_fraction <= 1.0):
            raise ValueError(f"replace_fraction must be a number in [0, 1], got {replace_fraction!r}")
        self.weight, self.replace_fraction = float(weight), float(replace_fraction)
        self._cache: tuple[Any, dict[str, Any]] | None = None
        self.mode = "penalty"

    def __repr__(self) -> str:
        return f"WindowEncoderTargets(weight={self.weight:g}, replace_fraction={self.replace_fraction:g})"

    def targets(self, model: Any, fitter: Any, dec: Any) -> dict[str, Any]:
        """Per hidden leaf: (frames (n,), columns (d,), target features (n, d)) of the clip of ``fitter``."""
        if self._cache is not None and self._cache[0] is fitter:
            return self._cache[1]
        enc = window_encoder(model)
        if enc is None:
            raise ValueError("WindowEncoderTargets needs a model with a window encoder (`hgplvm train-encoder "
                             "MODEL --window`)")
        prior = model.prior
        T = fitter.w.shape[0]
        frames = torch.arange(T)
        opt = fitter.opt
        heads = enc.clip_heads(fitter.y, fitter.w, frames, fitter.u, fitter.U, fitter.sigma, opt.loss, opt.loss_scale)
        z = {k: v[:, 0].to(fitter.dtype) for k, v in heads.items()}
        if "residual" in dec.dims and "residual" not in z:
            z["residual"] = torch.zeros(T, dec.num_columns, dtype=fitter.dtype)
        z = {k: z[k] for k in dec.dims}
        leaf_cols = [prior.leaf_columns(n) for n in prior.spec.leaves]
        with torch.no_grad():
            F = dec.features(z)
            hid = fitter.hidden_leaves(leaf_cols, frames)
        out = {}
        for k, leaf in enumerate(prior.spec.leaves):
            rows = hid[:, k].nonzero()[:, 0]
            if rows.numel():
                cols = torch.as_tensor(leaf_cols[k], dtype=torch.int64)
                out[leaf] = (rows, cols, F[rows][:, cols].double())
        self._cache = (fitter, out)
        return out

    def penalty_for(self, model: Any, fitter: Any, dec: Any, z: dict[str, torch.Tensor]):
        from .temporal_prior import feature_penalty

        tg = self.targets(model, fitter, dec)
        scale = model.prior.Y_scale.to(fitter.dtype)
        return feature_penalty(tg, fitter.w.shape[0], fitter.dtype, scale, self.weight)

    def replace(self, model: Any, fitter: Any, dec: Any, z: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self.replace_fraction == 0.0:
            return z
        if "residual" not in z:
            raise ValueError(f"{self!r} with replace_fraction > 0 needs the decoder's feature residual "
                             "(FitOptions.residual > 0 with free='all')")
        tg = self.targets(model, fitter, dec)
        with torch.no_grad():
            F = dec.features(z)
        out = dict(z)
        res = z["residual"].clone()
        scale = model.prior.Y_scale.to(res.dtype)
        for rows, cols, mu in tg.values():
            res[rows[:, None], cols[None, :]] += (self.replace_fraction * (mu.to(res.dtype) - F[rows][:, cols])
                                                  / scale[cols])
        out["residual"] = res
        return out
