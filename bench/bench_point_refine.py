"""The footage path's point refinement (``FitOptions.point_refine``, :mod:`estimators.point_refine`) on the
sequence protocol: its settings side by side, scored exactly as ``hgplvm evaluate --protocol sequence``.

A row is ``p<prior>_h<hidden weight>_s<filter>_it<steps>``: :data:`estimators.point_refine.POINT_PRIOR`
(radians), :data:`~estimators.point_refine.HIDDEN_WEIGHT`, ``temporal_filter`` (frames; the pose's and the
targets') and ``point_refine`` (Gauss-Newton steps), the rest of :data:`estimators.temporal_filter.FOOTAGE_OPTIONS`
as it is; ``base`` is the path without the refinement (``encoder_complete_filter``)::

    python bench/bench_point_refine.py --model M --clips CLIPS --rows base,p0.2_h0.3_s1_it1,p0.05_h0.3_s1_it1 \\
        [--seeds 0,1,2] [--json out.json]

M needs the dog encoder, a completion network and a points network (``hgplvm train-encoder M --completion
--clips TRAIN``, ``... --points --clips TRAIN``). Choose settings on clips the model was trained without (a
validation split of the training clips), never on the test clips. One torch thread.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _sequence_rows import run_rows

import estimators.evaluate_sequence as es
import estimators.point_refine as pr
from estimators.dog import DogModel
from estimators.evaluate import Method
from estimators.temporal_filter import FOOTAGE_OPTIONS

_fit = es.fit_to_joints


def _row_fit(model: Any, joints: Any, confidence: Any = None, **kw: Any) -> Any:
    """``fit_to_joints`` with the row's module constants (keys ``_prior``, ``_hidden``) set around it."""
    prior, hidden = kw.pop("_prior", pr.POINT_PRIOR), kw.pop("_hidden", pr.HIDDEN_WEIGHT)
    saved = pr.POINT_PRIOR, pr.HIDDEN_WEIGHT
    pr.POINT_PRIOR, pr.HIDDEN_WEIGHT = prior, hidden
    try:
        return _fit(model, joints, confidence, **kw)
    finally:
        pr.POINT_PRIOR, pr.HIDDEN_WEIGHT = saved


def row(model: DogModel, name: str) -> Method:
    base = {**FOOTAGE_OPTIONS, "init": "encoder", "refine": 0}
    if name == "base":
        return Method(name, model, {**base, "point_refine": 0}, "")
    m = re.fullmatch(r"p([\d.]+)_h([\d.]+)_s([\d.]+)_it(\d+)", name)
    if m is None:
        raise SystemExit(f"unknown row {name!r} (see the module docstring)")
    return Method(name, model, {**base, "_prior": float(m[1]), "_hidden": float(m[2]), "temporal_filter": float(m[3]),
                                "point_refine": int(m[4])}, "")


def main(argv: list[str] | None = None) -> int:
    return run_rows("bench/bench_point_refine.py", __doc__ or "", row, _row_fit, argv)


if __name__ == "__main__":
    raise SystemExit(main())
