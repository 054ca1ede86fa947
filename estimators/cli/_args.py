"""Argument types and checks shared by the ``hgplvm`` commands: they run while the command line is parsed
(or first thing in a handler), before any work; nothing heavy is imported here."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


class CLIError(ValueError):
    """Bad command-line input (a value, a JSON argument, an output path)."""


# argparse "type" functions: they run while the command line is parsed, before any work.
def int_at_least(lo: int, hi: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"from {lo} to {hi}"
            raise argparse.ArgumentTypeError(f"must be an integer {rng}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


def float_at_least(lo: float, *, open_: bool = False, hi: float = 1e6) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < lo or (open_ and v == lo):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>' if open_ else '>='} {lo:g}, got {text!r}")
        if v > hi:
            raise argparse.ArgumentTypeError(f"must be at most {hi:g}, got {text!r}")
        return v

    parse.__name__ = "number"
    return parse


def max_threads() -> int:
    return max(1, os.cpu_count() or 1)


def threads_arg(text: str) -> int:
    return int_at_least(1, max_threads())(text)


def latent_dims_arg(text: str) -> int | dict[str, int]:
    """``3`` (every node) or ``name=q,...``; each q an integer from 1 to 64."""
    text = text.strip()
    if "=" not in text:
        try:
            q = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer or name=q,...; got {text!r}") from None
        if not 1 <= q <= 64:
            raise argparse.ArgumentTypeError(f"latent dimension must be from 1 to 64, got {q}")
        return q
    out: dict[str, int] = {}
    for item in text.split(","):
        name, _, qs = item.partition("=")
        try:
            v = int(qs)
        except ValueError:
            raise argparse.ArgumentTypeError(f"bad entry {item!r} (use name=q, q an integer)") from None
        if not name.strip() or not 1 <= v <= 64:
            raise argparse.ArgumentTypeError(f"bad entry {item!r} (a node name and q from 1 to 64)")
        out[name.strip()] = v
    return out


def int_list(text: str) -> list[int]:
    try:
        out = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError("needs at least one integer")
    if any(v < 0 for v in out):  # seeds: numpy's SeedSequence takes none below 0 (it failed after the work)
        raise argparse.ArgumentTypeError(f"expected integers >= 0, got {text!r}")
    return out


def name_list(text: str) -> list[str]:
    out = [s.strip() for s in text.split(",") if s.strip()]
    if not out:
        raise argparse.ArgumentTypeError("needs at least one name")
    return out


def up_axis_arg(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(s) for s in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v) or not any(v):
        raise argparse.ArgumentTypeError(f"must be three finite numbers x,y,z, not all 0; got {text!r}")
    return v  # type: ignore[return-value]


def json_object(text: str) -> dict[str, Any]:
    """A JSON object given as text or as the path of a JSON file."""
    try:
        is_file = len(text) < 4096 and Path(text).is_file()
    except OSError:  # a name too long for the file system: JSON text
        is_file = False
    try:
        raw = Path(text).read_text() if is_file else text
    except (OSError, UnicodeDecodeError) as e:
        raise argparse.ArgumentTypeError(f"cannot read {text}: {e}") from None
    if len(raw) > 1_000_000:
        raise argparse.ArgumentTypeError("JSON argument over 1 MB")
    try:
        d = json.loads(raw)
    except (json.JSONDecodeError, RecursionError) as e:
        raise argparse.ArgumentTypeError(f"not valid JSON (nor a JSON file): {e}") from None
    if not isinstance(d, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object {{...}}, got {type(d).__name__}")
    return d


def tree_arg(text: str) -> str | dict[str, Any]:
    return text if text in ("dog", "flat") else json_object(text)


def noise_arg(text: str) -> str | dict[str, Any]:
    return text if text.isidentifier() else json_object(text)


def dataclass_kwargs(cls: Any, d: Mapping[str, Any], what: str, *, positive: Sequence[str] = ()) -> dict[str, Any]:
    """Check ``d`` against the fields of dataclass ``cls``: known keys, values of the defaults' types,
    numbers finite and >= 0 (> 0 for ``positive``; an integer field that must count something >= 1)."""
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise CLIError(f"{what}: unknown key(s) {unknown}; known: {sorted(fields)}")

    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    for k, v in d.items():
        f = fields[k]
        default = f.default if f.default is not dataclasses.MISSING else None
        if isinstance(default, bool):
            ok = isinstance(v, bool)
        elif isinstance(default, int):
            ok = isinstance(v, int) and not isinstance(v, bool) and v >= (1 if k in positive else 0)
        elif isinstance(default, float):
            ok = number(v) and math.isfinite(v) and (v > 0 if k in positive else v >= 0)
            if not ok and isinstance(v, list):  # a per-axis value (sigma, up)
                ok = len(v) == 3 and all(number(x) and math.isfinite(x) for x in v)
        elif isinstance(default, tuple) and all(number(x) for x in default):
            ok = isinstance(v, list) and len(v) == len(default) and all(number(x) and math.isfinite(x) for x in v)
        elif isinstance(default, tuple):  # e.g. groups of names: the class checks the contents
            ok = isinstance(v, list)
        elif isinstance(default, str):
            ok = isinstance(v, str)
        else:
            ok = v is None or number(v) or isinstance(v, (str, bool, list))
        if not ok:
            kind = {bool: "boolean", int: "integer", float: "number", tuple: "list of numbers", str: "string"}.get(
                type(default), "value")
            bound = " >= 1" if k in positive and isinstance(default, int) else " > 0" if k in positive else ""
            raise CLIError(f"{what}: {k!r} must be {'an' if kind[0] == 'i' else 'a'} {kind}{bound} (default {default!r}), got {v!r}")
    def frozen(v: Any) -> Any:
        return tuple(frozen(x) for x in v) if isinstance(v, list) else v

    return {k: frozen(v) for k, v in d.items()}


#: FitOptions fields that count something or scale something and must be positive
FIT_POSITIVE = ("sigma", "loss_scale", "starts", "candidates", "hypotheses", "temperature", "history", "tol",
                 "chunk", "w2_scale")


def checked_fit_options(d: Mapping[str, Any], what: str) -> dict[str, Any]:
    from ..fitting import FitOptions

    return dataclass_kwargs(FitOptions, d, what, positive=FIT_POSITIVE)


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and a.samefile(b))
    except OSError:
        return False


def check_output(path: str | None, what: str, *, inputs: Sequence[str | Path] = (), folder: bool = False) -> None:
    """Refuse an output path that would fail or destroy something, before any work: empty, a folder where
    a file is wanted (or a file where a folder is), one of the inputs, or a place that cannot be written."""
    if path is None:
        return
    if not str(path).strip():
        raise CLIError(f"{what}: empty path")
    p = Path(path)
    if folder:
        if p.exists() and not p.is_dir():
            raise CLIError(f"{what} {p}: exists and is not a folder")
    elif p.is_dir():
        raise CLIError(f"{what} {p}: is a folder; give a file name")
    for i in inputs:
        q = Path(i)
        if _same(p, q):
            raise CLIError(f"{what} {p}: is also an input ({q}); refusing to overwrite it")
        if not folder and q.is_dir() and p.suffix.lower() in (".bvh", ".amc", ".asf") \
                and p.resolve().is_relative_to(q.resolve()):
            raise CLIError(f"{what} {p}: is inside the input folder {q}; refusing to overwrite a motion file")
    d = p if folder and p.is_dir() else p.parent
    while not d.exists():
        d = d.parent
    if not d.is_dir():
        raise CLIError(f"{what} {p}: {d} is a file, not a folder")
    if not os.access(d, os.W_OK | os.X_OK):
        raise CLIError(f"{what} {p}: cannot write in {d}")
    if p.exists() and not folder and not os.access(p, os.W_OK):
        raise CLIError(f"{what} {p}: the file exists and is not writable")


def add_command(sub: Any, name: str, text: str, epilog: str | None = None) -> argparse.ArgumentParser:
    """A subcommand's parser, its description the help text as a sentence."""
    return sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".", epilog=epilog)


def add_common(p: argparse.ArgumentParser) -> None:
    """The options every built-in command takes: ``--threads``, ``--no-progress``, ``--debug``."""
    p.add_argument("--threads", type=threads_arg, default=None,
                   help=f"torch CPU threads, 1 to {max_threads()} (1 is fastest on a busy machine; "
                        "default: torch's choice)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show the traceback of an error")


def set_threads(n: int | None) -> None:
    """Set torch's thread count; without ``--threads``, warn when the machine is already busy.

    torch uses every core by default. On a loaded machine its threads compete with the other
    work, and the small exact solves of this library then run many times slower than on one
    thread (``hgplvm fit``'s set-up on a 2-core machine at load 2: 128 s against 9.8 s with
    ``--threads 1``). The warning names the fix rather than changing the count behind the
    user's back: the thread count changes the last digits of every figure.
    """
    import torch

    if n is not None:
        torch.set_num_threads(n)
        return
    note = busy_machine_note(torch.get_num_threads())
    if note:
        print(note, file=sys.stderr)


def busy_machine_note(threads: int) -> str | None:
    """A one-line warning when ``threads`` > 1 and the 1-minute load average leaves no core free."""
    if threads <= 1 or not hasattr(os, "getloadavg"):
        return None
    try:
        load = os.getloadavg()[0]
    except OSError:   # not available on this system
        return None
    cores = max_threads()
    if load < cores - 0.5:
        return None
    return (f"note: the machine is busy (load {load:.1f} on {cores} cores); torch's {threads} threads "
            "may run many times slower than --threads 1")
