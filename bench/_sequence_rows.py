"""The command line shared by the sequence-protocol bench scripts whose rows are probes of the fit.

Such a script names its rows (``row(model, name) -> Method``) and a stand-in for
:func:`estimators.fitting.fit_to_joints` that reads the row's private keys; :func:`run_rows` scores them exactly
as ``hgplvm evaluate --protocol sequence`` does, with the stand-in in place for the run only.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from _record import portable

import estimators.evaluate_sequence as es
from estimators.dog import DogModel
from estimators.evaluate import Method


def run_rows(script: str, doc: str, row: Callable[[DogModel, str], Method], fit: Callable[..., Any],
             argv: list[str] | None = None) -> int:
    """Parse ``--model --clips --rows [--seeds] [--json]``, score the rows with ``fit`` as the harness's fit (one
    torch thread), print the table and write the results (the command with portable paths) to ``--json``."""
    p = argparse.ArgumentParser(prog=script, description=doc.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--clips", required=True)
    p.add_argument("--rows", required=True, help="comma-separated rows (module docstring)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    model = DogModel.load(a.model)
    methods = [row(model, n) for n in a.rows.split(",")]
    saved = es.fit_to_joints
    es.fit_to_joints = fit
    try:
        res = es.evaluate_sequence(methods, a.clips, seeds=[int(s) for s in a.seeds.split(",")])
    finally:
        es.fit_to_joints = saved
    print(es.format_sequence_table(res))
    if a.json:
        res["command"] = portable(f"python {script} " + " ".join(argv if argv is not None else sys.argv[1:]))
        Path(a.json).write_text(json.dumps(res, indent=1))
        print(f"wrote {a.json}")
    return 0
