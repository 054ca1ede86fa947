"""Command-line options of whole-clip fitting and the sequence protocol, registered by
:mod:`estimators.cli` (argparse only here; the work is imported when a command runs)."""

from __future__ import annotations

import argparse
import json
from typing import Any

__all__ = ["add_evaluate_arguments", "add_fit_arguments", "fit_sequence_options", "dynamics_arg"]


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``hgplvm evaluate --protocol sequence`` (:mod:`estimators.evaluate_sequence`)."""
    g = p.add_argument_group("sequence protocol (--protocol sequence, docs/sequence_protocol.md)")
    g.add_argument("--protocol", choices=("frames", "sequence"), default="frames",
                   help="'frames': every --every-th frame, occlusion per frame (default); 'sequence': windows "
                        "of consecutive frames at 30 fps with lasting occlusions")
    g.add_argument("--window-seconds", type=float, default=4.0, help="window length (s)")
    g.add_argument("--windows-per-clip", type=int, default=2, help="windows per test clip (spread evenly)")
    g.add_argument("--dropout-fraction", type=float, default=0.0, help="share of frames with nothing visible")
    g.add_argument("--smoothness", type=float, default=1.0, help="smoothness of the hgplvm_smooth baseline "
                   "(choose it on training clips)")
    g.add_argument("--per-frame-model", default=None, help="model of the per-frame baselines (default --model)")
    g.add_argument("--sequence-options", default=None, help="SequenceOptions fields as JSON")


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    """``hgplvm fit --sequence-options``: options of whole-clip fitting with dynamics."""
    p.add_argument("--sequence-options", default=None, help="with --sequence on a model with dynamics: "
                   "SequenceOptions fields as JSON, e.g. '{\"dynamics_weight\": 1}' to use the learnt dynamics "
                   "(the clip's frame rate is --fps)")


def fit_sequence_options(args: argparse.Namespace, opts: dict) -> None:
    """Put ``--fps`` and ``--sequence-options`` into the fit options of ``hgplvm fit --sequence``."""
    import json

    if not opts.get("sequence"):
        return
    so = json.loads(args.sequence_options) if getattr(args, "sequence_options", None) else {}
    so.setdefault("fps", args.fps)
    opts.setdefault("sequence_options", so)


def dynamics_arg(text: str) -> Any:
    """The ``--dynamics`` command-line value: ``root``, names ``a,b`` or a JSON object."""
    text = text.strip()
    if text.startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"--dynamics is not valid JSON: {e}") from None
    if text in ("root", "true", "1"):
        return True
    return [n.strip() for n in text.split(",") if n.strip()]
