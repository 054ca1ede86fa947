"""Command-line options of whole-clip fitting and the sequence protocol, registered by
:mod:`estimators.cli` (argparse only here; the work is imported when a command runs)."""

from __future__ import annotations

import argparse
import json
from typing import Any

__all__ = ["add_evaluate_arguments", "add_fit_arguments", "fit_sequence_options", "add_hidden_prior", "dynamics_arg"]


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
    p.add_argument("--hidden-prior-clips", nargs="+", default=None, metavar="BVH",
                   help="training clips (BVH files or folders; never the clip being fitted) for the temporal "
                        "conditional of a hidden leg: the whole-clip fit (learnt dynamics off unless "
                        "--sequence-options gives dynamics_weight) with targets for a leg while it is hidden "
                        "(estimators.temporal_prior.HiddenLeafPrior, its defaults; one clip only; implies --sequence)")
    p.add_argument("--completion", nargs="?", type=float, const=3.0, default=None, metavar="C",
                   help="fill the clip's missing points with the model's completion network (estimators.completion, "
                        "`hgplvm train-encoder MODEL --completion`) at confidence C (default 3), then the "
                        "whole-clip fit (learnt dynamics off unless --sequence-options gives dynamics_weight; "
                        "implies --sequence)")


def fit_sequence_options(args: argparse.Namespace, opts: dict) -> None:
    """Put ``--fps`` and ``--sequence-options`` into the fit options of ``hgplvm fit --sequence``."""
    import json

    if not opts.get("sequence"):
        if getattr(args, "sequence_options", None):  # ignored before: a per-frame fit has no such options
            raise ValueError("--sequence-options are the whole-clip fit's: they need --sequence (or --smoothness, "
                             "--completion, --hidden-prior-clips)")
        return
    so = json.loads(args.sequence_options) if getattr(args, "sequence_options", None) else {}
    c = getattr(args, "completion", None)
    if c is not None:
        if not c > 0:
            raise ValueError(f"--completion must be a confidence > 0, got {c}")
        so.setdefault("completion", c)
        so.setdefault("dynamics_weight", 0.0)
    if getattr(args, "fps", None) is not None:  # else the joints file's (hgplvm fit), else SequenceOptions' 30
        so.setdefault("fps", args.fps)
    opts.setdefault("sequence_options", so)


def add_hidden_prior(args: argparse.Namespace, model: Any, opts: dict, fps: float) -> None:
    """``hgplvm fit --hidden-prior-clips``: the :class:`~estimators.temporal_prior.HiddenLeafPrior` of those
    clips at the fitted clip's frame rate ``fps`` into ``opts["sequence_options"]`` (dynamics weight 0
    unless given)."""
    if not getattr(args, "hidden_prior_clips", None):
        return
    from .dog import read_motions
    from .temporal_prior import HiddenLeafPrior

    motions = read_motions(args.hidden_prior_clips, progress=getattr(args, "progress", False))
    if not motions:
        raise ValueError(f"--hidden-prior-clips: no BVH clips in {args.hidden_prior_clips}")
    so = dict(opts.get("sequence_options") or {})
    so.setdefault("dynamics_weight", 0.0)
    so["hidden_prior"] = HiddenLeafPrior.from_clips(model, motions, fps=fps)
    opts["sequence"], opts["sequence_options"] = True, so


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
