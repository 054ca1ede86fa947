"""Fast answers for footage on the sequence protocol (issue #13): the dog encoder per frame, filtered over
time, with the completion network's points first, and the variants that were measured beside them.

Every row is scored exactly as ``hgplvm evaluate --protocol sequence`` scores (the same windows and seeds,
:func:`estimators.evaluate_sequence.evaluate_sequence`). The product's rows are fit options
(``temporal_filter``, ``completion``); the probes are answers the product does not give:

``encoder_s<S>``          the encoder alone, ``temporal_filter`` S (0: off)
``joints_s<S>``           the encoder's joints filtered by a Gaussian of S frames (points, not a valid pose)
``complete_s<S>``         missing points from the completion network first (``completion`` 1), then as above
``points``                the completion network's points for every point (no skeleton)
``points_net``            the same from the points network (``hgplvm train-encoder --points``)
``all_points_s<S>``       every point replaced by the completion network's, then the encoder, filter S
``input_s<S>_m<K>``       the input points filtered over time first (a running median of K frames, then a
                          Gaussian of S frames, each point over the frames it is seen), then ``complete_s1``

    python bench/bench_sequence_fast.py --model M --clips CLIPS --rows encoder_s0,encoder_s1.5,complete_s1.5 \\
        [--seeds 0,1,2] [--json out.json]

M needs a dog encoder, and a completion network for the ``complete``, ``points``, ``all_points`` and
``input`` rows (``hgplvm train-encoder M --completion --clips TRAIN``). One torch thread.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _sequence_rows import run_rows

import estimators.evaluate_sequence as es
from estimators.alignment import up_rotation
from estimators.completion import completion, points_network
from estimators.dog import DogModel
from estimators.evaluate import Method
from estimators.fit_options import FitOptions
from estimators.temporal_filter import filter_over_time, median_over_time
from estimators.weights import fitting_weights

_fit = es.fit_to_joints


class _Points:
    def __init__(self, joints: np.ndarray) -> None:
        self.joints = joints


def _network_points(model: DogModel, X: np.ndarray, C: np.ndarray, net: str = "completion") -> np.ndarray:
    comp = completion(model) if net == "completion" else points_network(model)
    if comp is None:
        raise SystemExit(f"this row needs a {net} network in the model file")
    opt = FitOptions()
    u = torch.tensor(opt.up, dtype=torch.float64)
    W = fitting_weights(X, model.skeleton, C)
    pred, _ = comp.predict(torch.as_tensor(np.nan_to_num(X)), torch.as_tensor(W), u, up_rotation(u),
                           torch.full((3,), float(opt.sigma), dtype=torch.float64), opt.loss, opt.loss_scale)
    return pred.numpy()


def _filtered_input(X: np.ndarray, sigma: float, median: int) -> np.ndarray:
    """The product's running median (``FitOptions.input_median``), then a Gaussian of ``sigma`` frames over the
    frames where each point is seen."""
    out = median_over_time(np.asarray(X, dtype=np.float64), median)
    for p in range(out.shape[1]):
        seen = np.flatnonzero(np.isfinite(out[:, p]).all(-1))
        if seen.size > 1 and sigma > 0:
            out[seen, p] = filter_over_time(torch.as_tensor(out[seen, p]), torch.as_tensor(seen), out.shape[0],
                                            sigma).numpy()
    return out


def _probe_fit(model: Any, joints: Any, confidence: Any = None, **kw: Any) -> Any:
    """``fit_to_joints`` with the probes' steps (keys starting with ``_``) around it."""
    probe = {k: kw.pop(k) for k in list(kw) if k.startswith("_")}
    if not probe:
        return _fit(model, joints, confidence, **kw)
    X = np.asarray(joints, dtype=np.float64)
    C = np.ones(X.shape[:2]) if confidence is None else np.asarray(confidence, dtype=np.float64)
    if probe.get("_points"):
        return _Points(_network_points(model, X, C, probe["_points"]))
    if probe.get("_all_points"):
        X, C = _network_points(model, X, C), np.ones(X.shape[:2])
    if "_input" in probe:
        X = _filtered_input(X, *probe["_input"])
    res = _fit(model, X, C, **kw)
    if probe.get("_joints_sigma"):
        return _Points(gaussian_filter1d(np.asarray(res.joints), probe["_joints_sigma"], axis=0, mode="nearest"))
    return res


def row(model: DogModel, name: str) -> Method:
    enc = {"init": "encoder", "refine": 0}
    if m := re.fullmatch(r"encoder_s([\d.]+)", name):
        return Method(name, model, {**enc, "temporal_filter": float(m[1])}, "")
    if m := re.fullmatch(r"joints_s([\d.]+)", name):
        return Method(name, model, {**enc, "_joints_sigma": float(m[1])}, "")
    if m := re.fullmatch(r"complete_s([\d.]+)", name):
        return Method(name, model, {**enc, "completion": 1.0, "temporal_filter": float(m[1])}, "")
    if name in ("points", "points_net"):
        return Method(name, model, {"_points": "completion" if name == "points" else "points"}, "")
    if m := re.fullmatch(r"all_points_s([\d.]+)", name):
        return Method(name, model, {**enc, "_all_points": True, "temporal_filter": float(m[1])}, "")
    if m := re.fullmatch(r"input_s([\d.]+)_m(\d+)", name):
        return Method(name, model, {**enc, "completion": 1.0, "temporal_filter": 1.0,
                                    "_input": (float(m[1]), int(m[2]))}, "")
    raise SystemExit(f"unknown row {name!r} (see the module docstring)")


def main(argv: list[str] | None = None) -> int:
    return run_rows("bench/bench_sequence_fast.py", __doc__ or "", row, _probe_fit, argv)


if __name__ == "__main__":
    raise SystemExit(main())
