"""The ``hgplvm`` command line, thin over the library.

- ``hgplvm train [BVH files or folders] --out MODEL``: train a motion prior (the dog tree, a flat GPLVM or a
  JSON spec) on BVH clips, or on the built-in procedural gaits when no data is given; it prints an estimate
  of the training time before it starts, and Ctrl-C saves the best state so far;
- ``hgplvm fit --model MODEL --joints FILE --out FIT.npz [--bvh FIT.bvh]``: fit a model to 3D joints
  (``.npz``, ``.npy``, ``.csv`` or ``.json``; layouts in :mod:`estimators.joints_file`);
  ``hgplvm fit --model MODEL INPUT... --out-dir DIR [--scheduler serial|local|ADDRESS] [--workers N]``:
  many clips, one task per clip, on Dask (:mod:`estimators.batch`);
- ``hgplvm evaluate --model MODEL --clips DIR --json OUT [--scheduler ...]``: the evaluation protocol
  (docs/evaluation.md; with ``--scheduler`` one task per clip and seed);
- ``hgplvm demo``: train on the procedural gaits (or ``--data DIR``), fit simulated noisy joints of held-out
  motion, print the metric table, write a latent-space plot, a fitted-vs-true pose figure and a BVH;
- ``hgplvm frontend ...``: the keypoint frontend (when :mod:`estimators.frontend` is installed);
- ``hgplvm sample ...``: emcee posterior samples of fitted poses (:mod:`estimators.sample_cli`).

Arguments are checked before any work (numbers, JSON, output paths); nothing heavy (torch) is imported
for ``--help``. Errors: a library error (``ValueError`` and its subclasses, ``OSError``, unreadable files)
prints one line on stderr and exits 2; any other exception prints one line and exits 1; Ctrl-C exits 130;
``--debug`` (or ``HGPLVM_DEBUG=1``) shows the traceback.

One module per built-in command, each with ``add_parser(subparsers)`` (its options) and ``run(args)`` (its
handler): :mod:`~estimators.cli.train`, :mod:`~estimators.cli.fit`, :mod:`~estimators.cli.evaluate`,
:mod:`~estimators.cli.demo`; the argument types and output-path checks they share are in ``_args``. This
module builds the parser, adds the plugin commands (:data:`PLUGINS`) and runs :func:`main`.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any

from . import demo, evaluate, fit, train
from ._args import CLIError, check_output

# the names of the single-module cli, kept importable from here
from ._args import checked_fit_options as _fit_options  # noqa: F401
from ._args import dataclass_kwargs as _dataclass_kwargs  # noqa: F401
from .demo import DEMO_HELD_OUT, demo_held_out_motions
from .train import EVALS_PER_ITERATION

__all__ = ["main", "build_parser", "PLUGINS", "CLIError", "DEMO_HELD_OUT", "demo_held_out_motions",
           "EVALS_PER_ITERATION"]


#: Commands of other modules, added when those modules exist: name -> (module, function(subparsers)).
#: Their modules must import nothing heavy at import time (``hgplvm --help`` loads them all).
PLUGINS = {
    "frontend": ("estimators.frontend.cli", "add_frontend_commands"),
    "sample": ("estimators.sample_cli", "add_sample_command"),
    "explore": ("estimators.explore.cli", "add_parser"),
    "train-encoder": ("estimators.encoder_cli", "add_encoder_command"),
}


class _HelpFormatter(argparse.HelpFormatter):
    """Help with every option's default shown (unless it is None/False or the help already says it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if (action.default is None or action.default is False or action.default == argparse.SUPPRESS
                or "default" in h.lower() or action.nargs == 0
                or (not action.option_strings and action.nargs not in ("?", "*"))):
            return h
        if isinstance(action.default, (list, tuple)):
            return h + " (default: " + " ".join(str(v) for v in action.default).replace("%", "%%") + ")"
        return h + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """The project's parser class: the help formatter above, for every (sub)command, plugins' included."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hgplvm")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser(include: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``hgplvm`` parser; ``include`` names the plugin commands to add (default all that exist)."""
    parser = _Parser(prog="hgplvm", description="Hierarchical GP-LVM motion priors for dogs: train, fit to "
                     "3D joints, evaluate, demo.", epilog="Run 'hgplvm COMMAND --help' for a command's options.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    train.add_parser(sub)
    f = fit.add_parser(sub)
    e = evaluate.add_parser(sub)
    from .. import batch  # INPUT... --out-dir, --scheduler, --workers (imports no dask)

    batch.add_arguments(f, e)
    e.set_defaults(option_defaults=evaluate.option_defaults(e))
    demo.add_parser(sub)

    import importlib

    for name, (module, func) in PLUGINS.items():
        if include is not None and name not in include:
            continue
        try:
            add = getattr(importlib.import_module(module), func, None)
        except ImportError:
            add = None
        if add is not None:
            add(sub)
    return parser


#: Output paths of plugin commands, checked (like the built-in commands') before any work:
#: (command, sub-command or None) -> ((output attribute, (input attributes...)), ...).
_PLUGIN_OUTPUTS: dict[tuple[str, str | None], tuple[tuple[str, tuple[str, ...]], ...]] = {
    ("sample", None): (("out", ("model", "joints")), ("summary", ("model", "joints", "out")),
                       ("save_model_error", ("model", "joints", "out")), ("hdf5", ("model", "joints", "out"))),
    ("train-encoder", None): (("out", ("clips",)),),  # --out MODEL itself is its default (replace it)
    ("frontend", "train"): (("out", ("data",)),),
    ("frontend", "predict"): (("output", ("checkpoint", "input")),),
    ("frontend", "render"): (("out", ("data",)),),
}


def _check_plugin_outputs(args: argparse.Namespace) -> None:
    key = (args.command, getattr(args, "frontend_command", None))
    for out, inputs in _PLUGIN_OUTPUTS.get(key, ()):
        paths: list[str] = []
        for name in inputs:
            v = getattr(args, name, None)
            paths += [] if v is None else [v] if isinstance(v, str) else list(v)
        check_output(getattr(args, out, None), "--" + out.replace("_", "-"), inputs=paths)


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean bad input (a message for the user, exit 2), not a bug."""
    import zipfile

    return (ValueError, OSError, EOFError, zipfile.BadZipFile, MemoryError, OverflowError, ImportError)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 2000 else text[:2000] + " ..."


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hgplvm`` command line; returns the exit status (0 ok, 1 unexpected error, 2 bad input,
    130 interrupted)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False)) or os.environ.get("HGPLVM_DEBUG", "") not in ("", "0")
    name = f"hgplvm {args.command}"
    try:
        fn = getattr(args, "func", None) or getattr(args, "frontend_func", None)
        if fn is None:
            parser.print_help()
            return 2
        _check_plugin_outputs(args)
        return int(fn(args))
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except _user_errors() as err:
        if debug:
            import traceback

            traceback.print_exc()
        print(f"{name}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except Exception as err:
        if debug:
            raise
        print(f"{name}: error: unexpected {type(err).__name__}: {_one_line(err)} (a bug or an unchecked input; "
              "--debug shows the traceback)", file=sys.stderr)
        return 1
