"""Temporal completion of hidden joints: a network that reads a clip's noisy joints in the frames around a
frame and predicts every point of that frame, the pseudo-observations of the whole-clip fit's hidden points.

Why (bench/RESULTS.md, #12 "session 9"): on windows of the training clips a model was trained without, a
plain MLP from the frames within +-1 s of a frame to its points fills a hidden leg better (32.4 mm) than the
tree's whole-clip fit with the temporal particle conditional's targets (35.5 mm), and far faster, but its
output is a jittery point cloud (acceleration error 19.7 against 7.1 mm/frame^2) with no skeleton; the
window encoder that predicts the tree's latents instead (:mod:`estimators.window_encoder`) loses the gain
through the GP means (37.8 mm). So the network completes the *data*: ``SequenceOptions(completion=c)``
fills every missing point of a clip with the network's prediction at confidence ``c`` (by default
:data:`DEFAULT_CONFIDENCE` when the model file has a network), and the whole-clip fit (forward kinematics of
the dog's skeleton, the tree's prior, the temporal terms) fits those as it fits the seen points, with ``c``
times their weight: 29.3 mm on the same windows, better than either alone.

The network (a :class:`hgplvm.encoder.LatentEncoder` of kind ``"dog_points_window"``, stored in the model
file as the encoder ``"dog_completion"``): the inputs are :func:`estimators.window_encoder.window_inputs`
(the frames at ``offsets`` around the frame, in its canonical frame: the robust closed-form yaw and
translation of the model's mean pose to the frame's visible points); the output is every point of the frame
in that canonical frame, mapped back to the camera. Trained (:func:`train_completion`) on the training clips
through the sequence protocol's simulation (4 s chunks at random phases, ``draws`` passes; noise, outliers,
a leg hidden for 0.3-1.5 s about 30 % of the time) by the mean point distance (the MPJPE). No GP, no test
clip.
"""

from __future__ import annotations

import math
import numbers
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from hgplvm.encoder import LatentEncoder, attach_encoder, get_encoder, train_encoder

from ._option_checks import check_fields
from .dog_encoder import template_alignments
from .window_encoder import DEFAULT_OFFSETS, _Chunks, _simulate_chunks, window_inputs

__all__ = ["Completion", "CompletionOptions", "COMPLETION_NAME", "POINTS_NAME", "POINTS_OPTIONS", "DEFAULT_CONFIDENCE",
           "completion", "points_network", "train_completion", "train_points", "complete_clip", "completion_confidence"]

#: Name of the completion network in a model file.
COMPLETION_NAME = "dog_completion"
#: Name of the points network (the same network with weight decay, for the seen points: :func:`train_points`).
POINTS_NAME = "dog_points"
_KIND = "dog_points_window"
#: The completed points' confidence (``SequenceOptions.completion=None``, the harness's ``hgplvm_complete``),
#: chosen on windows of the 8 training clips a model was trained without (bench/RESULTS.md, #12 "session 9";
#: hidden leg, 3 seeds): 35.1 / 31.8 / 29.6 / **29.3** / 29.9 mm at 0.1 / 0.3 / 1 / 3 / 10.
DEFAULT_CONFIDENCE = 3.0
#: Fewest visible points of a frame for its canonical alignment (fewer: the frame is not completed).
MIN_VISIBLE = 3


@dataclass(frozen=True)
class CompletionOptions:
    """How :func:`train_completion` trains: bench/bench_sequence_direct.py's network (fixed before any run),
    with 20000 steps and 8 passes (chosen on the held-out windows over 10000 and 4, which gave 29.3 mm on the
    hidden leg against 27.7: bench/RESULTS.md, #12 "session 9"; ~17 minutes of a core on the 34 clips).

    Attributes
    ----------
    offsets, fps
        The frames (at ``fps``) read around the predicted one; must contain 0.
    hidden
        Hidden layer widths (SiLU).
    draws
        Passes of the simulation over every training clip.
    steps, batch, lr
        Adam steps, batch size, learning rate (cosine decay).
    drop_sites
        The fraction of chunks without their end sites.
    weight_decay
        AdamW's decoupled weight decay (0: plain Adam, the default). 1.0 predicts the held-out windows of 8
        training clips better (seen points 3.8 mm, hidden 0.5), but it was not checked through the fits on that
        split, and on the test clips the fits' hidden leg came out 0.5 mm worse (bench/RESULTS.md, session 14).
    standardise
        True: each input coordinate standardised by its training mean and deviation, the outputs by 0.1 m
        (the completion network's); False: the canonical coordinates in metres as they are, the outputs in
        metres (session 12's points network: on the held-out windows of 8 training clips it predicts the *seen*
        points 2.5 mm better, the hidden ones 3 mm worse, bench/RESULTS.md; since session 14 the points network
        is standardised with weight decay instead, :data:`POINTS_OPTIONS`).
    seed
        Seed of the simulation, the initialisation and the sampling.
    """

    offsets: Sequence[int] = DEFAULT_OFFSETS
    fps: float = 30.0
    hidden: Sequence[int] = (512, 512, 512)
    draws: int = 8
    steps: int = 20000
    batch: int = 256
    lr: float = 1e-3
    drop_sites: float = 0.1
    standardise: bool = True
    weight_decay: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"draws": 1, "steps": 1, "batch": 1}, ("fps", "lr"), ("weight_decay",), ("hidden",),
                      ("standardise",))
        offs = list(self.offsets) if isinstance(self.offsets, (Sequence, np.ndarray)) and not isinstance(self.offsets, str) else []
        whole = all(isinstance(o, numbers.Integral) and not isinstance(o, bool) for o in offs)
        if not (whole and 0 in offs and len(set(offs)) == len(offs)):
            raise ValueError(f"CompletionOptions.offsets must be distinct integers containing 0, got {self.offsets!r}")
        if not 0 <= self.drop_sites <= 1:
            raise ValueError(f"CompletionOptions.drop_sites must be in [0, 1], got {self.drop_sites!r}")


class Completion:
    """A trained completion network bound to its model (module docstring)."""

    def __init__(self, net: LatentEncoder) -> None:
        if net.kind != _KIND:
            raise ValueError(f"not a dog completion network (kind {net.kind!r})")
        self.net = net
        self.num_points = int(net.extra["num_points"])
        self.template = torch.tensor(net.extra["template"], dtype=torch.float64)
        self.offsets = torch.tensor([int(o) for o in net.extra["offsets"]], dtype=torch.int64)
        self.fps = float(net.extra["fps"])

    def alignments(self, a: torch.Tensor, w: torch.Tensor, u: torch.Tensor, U: torch.Tensor, sigma: torch.Tensor,
                   loss: str = "huber", c: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Each frame's template -> camera rotation (T, 3, 3) and translation (T, 3)
        (:func:`~estimators.dog_encoder.template_alignments`)."""
        return template_alignments(self.template, a, w, u, U, sigma, loss, c)

    def predict(self, a: torch.Tensor, w: torch.Tensor, u: torch.Tensor, U: torch.Tensor, sigma: torch.Tensor,
                loss: str = "huber", c: float = 4.0, chunk: int = 2048, cache: dict | None = None,
                frames: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Every point (T, P, 3) (camera space, float64) of a clip ``a`` (T, P, 3; any value where ``w`` is 0)
        with weights ``w`` (T, P), and (T,) True where the frame could be completed (at least
        :data:`MIN_VISIBLE` visible points and a finite prediction); ``chunk`` frames at a time. ``cache``: a
        dict that keeps the frames' alignments for another network of the same template on the same input.
        ``frames`` (T,) bool: predict only these (the others NaN and not ok)."""
        a, w = a.double(), w.double()
        T, P = w.shape
        vis = w > 0
        hit = cache.get("alignments") if cache is not None else None
        if hit is not None and torch.equal(hit[0], self.template) and hit[1].shape[0] == T:
            R, t = hit[1], hit[2]
        else:
            R, t = self.alignments(a, w, u.double(), U.double(), sigma.double(), loss, c)
            if cache is not None:
                cache["alignments"] = (self.template, R, t)
        ok = vis.sum(1) >= MIN_VISIBLE
        R = torch.where(ok[:, None, None], R, torch.eye(3, dtype=R.dtype))
        t = torch.where(ok[:, None], torch.nan_to_num(t), torch.zeros((), dtype=t.dtype))
        rows = torch.arange(T) if frames is None else torch.as_tensor(frames, dtype=torch.bool).nonzero()[:, 0]
        canon = torch.full((T, self.num_points * 3), math.nan, dtype=torch.float64)
        for s in range(0, rows.numel(), chunk):  # memory bounded for long clips
            sel = rows[s:s + chunk]
            x, m = window_inputs(self.offsets, self.num_points, a, vis & ok[:, None], R, t, sel)
            with torch.no_grad():
                canon[sel] = self.net.forward_flat(x.float(), m).double()
        cam = canon.reshape(T, self.num_points, 3)[:, :P] @ R.transpose(1, 2) + t[:, None]
        ok &= torch.isfinite(cam).all(-1).all(-1)
        return cam, ok


def completion(model: Any) -> Completion | None:
    """The completion network of a :class:`~estimators.dog.DogModel` (or its prior), or None."""
    return _network(model, COMPLETION_NAME)


def points_network(model: Any) -> Completion | None:
    """The points network of a :class:`~estimators.dog.DogModel` (or its prior), or None."""
    return _network(model, POINTS_NAME)


def _network(model: Any, name: str) -> Completion | None:
    prior = getattr(model, "prior", model)
    net = get_encoder(prior, name) if hasattr(prior, "nodes") else None
    return None if net is None else Completion(net)


def _template(dm: Any) -> torch.Tensor:
    from .encoder_samples import _training_points

    pts = _training_points(dm)
    return (pts - pts.mean(1, keepdim=True)).mean(0)


def train_completion(dm: Any, motions: Sequence[Any], options: CompletionOptions | None = None, *,
                     attach: bool = True, progress: bool = False, name: str = COMPLETION_NAME,
                     **fields: Any) -> tuple[Completion, dict[str, Any]]:
    """Train the completion network of ``dm`` on the training clips ``motions`` (module docstring);
    ``**fields`` replace those of ``options``; ``name``: the network's name in the model file. Returns
    (Completion, record), ``record["seconds"]`` the training time (simulation included)."""
    bad = sorted(set(fields) - set(CompletionOptions.__dataclass_fields__))
    if bad:
        raise TypeError(f"train_completion() got unexpected keyword arguments {bad}")
    o = replace(options or CompletionOptions(), **fields)
    if not motions:
        raise ValueError("train_completion needs training clips (motions)")
    t0 = time.perf_counter()
    rng = np.random.default_rng(o.seed)
    torch.manual_seed(o.seed)
    template = _template(dm)
    P = int(template.shape[0])
    O = len(o.offsets)
    net = LatentEncoder(O * 3 * P, [("points", 3 * P)], o.hidden, kind=_KIND,
                        extra={"num_points": P, "template": np.round(template.numpy(), 6).tolist(),
                               "offsets": [int(v) for v in o.offsets], "fps": float(o.fps)})
    comp = Completion(net)
    data = _Chunks(comp.template, *_simulate_chunks(dm, motions, o, rng))
    N = data.vis.shape[0]

    def sample(g: np.random.Generator, b: int):
        return data.sample(comp.offsets, P, torch.as_tensor(g.integers(0, N, b)))

    with torch.no_grad():  # inputs standardised on a first batch; outputs start at the template
        x, m, _ = sample(np.random.default_rng(o.seed + 1), 4096)
        net.set_normalisation(x, m, template.reshape(1, -1).float().expand(2, -1))
        if not o.standardise:  # metres in, metres out
            net.in_mean.zero_()
            net.in_scale.fill_(1.0)
        net.out_mean.copy_(template.reshape(-1).float())
        net.out_scale.fill_(0.1 if o.standardise else 1.0)
        last = net.net[-1]
        assert isinstance(last, torch.nn.Linear)
        last.weight.zero_()
        last.bias.zero_()

    def loss(enc: LatentEncoder, x: torch.Tensor, m: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        return (enc.forward_flat(x, m).reshape(truth.shape) - truth).norm(dim=-1).mean()

    sim_seconds = time.perf_counter() - t0
    rec = train_encoder(net, sample, steps=o.steps, batch=o.batch, lr=o.lr, seed=rng, normalise=False, loss=loss,
                        weight_decay=o.weight_decay, progress=progress, desc=name.removeprefix("dog_"))
    rec.update({"seconds": time.perf_counter() - t0, "simulation_seconds": sim_seconds, "frames": int(N),
                "draws": o.draws, "offsets": [int(v) for v in o.offsets], "fps": o.fps, "clips": len(motions),
                "hidden": [int(h) for h in o.hidden], "train_mpjpe_mm": 1000.0 * float(rec["loss"])})
    net.extra["training"] = {k: rec[k] for k in ("seconds", "steps", "frames", "draws", "train_mpjpe_mm")}
    net.extra["training"]["weight_decay"] = float(o.weight_decay)
    net.extra["standardise"] = bool(o.standardise)
    if attach:
        attach_encoder(dm.prior, net, name)
    return comp, rec


#: How :func:`train_points` trains: the completion network's options with AdamW's weight decay 1.0, chosen through the
#: footage path (``encoder_points``) on the held-out windows of the 8 training clips a model was trained without:
#: 17.2 / 16.6 / 26.2 mm (all / visible / hidden leg) against 17.5 / 16.9 / 26.3 for session 12's network on raw inputs
#: (``standardise=False, steps=10000, draws=4``), which a decay makes worse (bench/RESULTS.md, session 14).
POINTS_OPTIONS = CompletionOptions(weight_decay=1.0)


def train_points(dm: Any, motions: Sequence[Any], options: CompletionOptions | None = None, *,
                 attach: bool = True, progress: bool = False, **fields: Any) -> tuple[Completion, dict[str, Any]]:
    """Train the points network of ``dm`` (:data:`POINTS_NAME`; the targets of ``FitOptions.point_refine``,
    :mod:`estimators.point_refine`) on the training clips ``motions``: :func:`train_completion` with
    :data:`POINTS_OPTIONS` (``**fields`` replace them)."""
    return train_completion(dm, motions, options or POINTS_OPTIONS, attach=attach, progress=progress,
                            name=POINTS_NAME, **fields)


def completion_confidence(model: Any, requested: float | None, fps: float) -> float:
    """The confidence of the completed points for ``SequenceOptions.completion = requested``: itself when
    given, else :data:`DEFAULT_CONFIDENCE` when ``model`` has a completion network of frame rate ``fps`` and
    0 otherwise."""
    if requested is not None:
        return float(requested)
    comp = completion(model)
    return DEFAULT_CONFIDENCE if comp is not None and abs(comp.fps - fps) <= 1e-3 * fps else 0.0


def rate_mismatch(model: Any, fps: float) -> str | None:
    """Why the model's completion network cannot read a clip at ``fps`` (it reads frames at its own rate; its
    windows, and the footage path's median and filter widths, are in those frames), or None when it can or
    the model has none."""
    comp = completion(model)
    if comp is None or abs(comp.fps - fps) <= 1e-3 * fps:
        return None
    return f"the completion network reads frames at {comp.fps:g} fps, the clip is at {fps:g} fps: resample the clip"


def complete_clip(model: Any, X: np.ndarray, C: np.ndarray | None, confidence: float, opt: Any, fps: float,
                  cache: dict | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """The clip's joints ``X`` (T, P, 3; NaN = missing) and confidences ``C`` (T, P) with every missing point
    of a completable frame replaced by the model's completion network's prediction at ``confidence``
    (``SequenceOptions.completion``; ``C`` None: all 1); ``opt``: the fit's :class:`~estimators.fit_options.FitOptions` (its up
    axis, sigma and robust loss align the frames); ``cache``: as :meth:`Completion.predict`'s. Returns (X', C',
    points filled)."""
    from .alignment import up_rotation
    from .weights import fitting_weights

    comp = completion(model)
    if comp is None:
        raise ValueError("completion > 0 (FitOptions or SequenceOptions) needs a model file with a completion network: "
                         "add one with `hgplvm train-encoder MODEL --completion --clips TRAIN`")
    mismatch = rate_mismatch(model, fps)
    if mismatch:
        raise ValueError(f"{mismatch} (SequenceOptions.fps)")
    C = np.ones(X.shape[:2]) if C is None else np.asarray(C, dtype=np.float64)
    miss = ~np.isfinite(X).all(-1) | ~(C > 0)
    if not miss.any():
        return X, C, 0
    u = torch.as_tensor(np.asarray(opt.up, dtype=np.float64))
    u = u / u.norm()
    sig = torch.as_tensor(np.broadcast_to(np.asarray(opt.sigma, dtype=np.float64), (3,)).copy())
    a = torch.as_tensor(np.nan_to_num(X))
    # the fitting weights, as in the network's training (_Chunks: its frames' alignments)
    w = torch.as_tensor(np.where(miss, 0.0, fitting_weights(X, model.skeleton, C)))
    pred, ok = comp.predict(a, w, u, up_rotation(u), sig, opt.loss, opt.loss_scale, cache=cache,
                            frames=torch.as_tensor(miss.any(1)))  # only the frames with a point to fill
    fill = miss & ok.numpy()[:, None]
    X2, C2 = X.copy(), C.copy()
    X2[fill] = pred.numpy()[fill]
    C2[fill] = float(confidence)
    return X2, C2, int(fill.sum())
