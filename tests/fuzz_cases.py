"""Mutation fuzzing of everything the packages read: one *family* per kind of input (issue #19).

A family is a :class:`Family`: ``setup(workdir)`` builds the unmutated artefacts once (from the real data in
``../shared/data`` where there are files to read), and ``case(ctx, rng, workdir)`` mutates them with a
seeded ``numpy`` generator and feeds the result to the library. A case either

- is accepted (and then passes the family's consistency checks: a read motion is finite and writes back to
  text the reader takes again; a loaded model equals the original unless its checksum was recomputed),
- or raises one of the family's library errors (``BVHError``, ``AcclaimError``, ``ModelFileError``, ...);

anything else is a finding: an ``other`` exception, a ``hang`` (over the time limit) or a ``silent`` change
(a corrupted model file loaded with different values). :func:`run_case` classifies one case;
``tests/test_fuzz.py`` runs a few dozen per family under hypothesis (seeded, derandomised) and
``bench/bench_fuzz.py`` runs many and prints the counts. A new family is one more entry in
:data:`FAMILIES`. The ``cli`` family runs ``hgplvm fit/train/evaluate/sample`` in-process
(``estimators.cli.main``) on a tiny model trained once: exit 2 (a one-line error) is its "library error";
exit 1 or 130, a traceback without ``--debug``, a temporary file or an unreadable output left behind are
findings, and a changed model file is a silent change.
"""

from __future__ import annotations

import json
import math
import signal
import struct
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Family", "FAMILIES", "families", "run_case", "SilentChange", "Hang", "mutate_text", "mutate_json"]


class SilentChange(AssertionError):
    """A mutated input was accepted and gave a different result without any error."""


class Hang(Exception):
    """A case ran past its time limit."""


@dataclass(frozen=True)
class Family:
    """One kind of input: how to build the originals and how to run one mutated case."""

    name: str
    library_errors: tuple[type[BaseException], ...]
    setup: Callable[[Path], Any]
    case: Callable[[Any, np.random.Generator, Path], str]
    description: str = ""


# ---------------------------------------------------------------------------------------------- mutators
_TOKENS = ["abc", "1e999", "-1e999", "nan", "inf", "-", "{", "}", "[", "]", "0", "-1", "7", "-3.5", "1e-320",
           "1e308", "99999999999999999999", "0x10", "1_0", "\xe9", "\u0663", "", "JOINT", "End", "Site", "ROOT",
           "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame", "Time:", "begin", "end", ":hierarchy",
           ":bonedata", "root", "dof", "rx", "tx", "length", "axis", "XYZ", "XXY"]


def mutate_text(data: bytes, rng: np.random.Generator, max_ops: int = 3) -> bytes:
    """Line, token and byte mutations of a text file (1 to ``max_ops`` of them)."""
    lines = data.split(b"\n")
    for _ in range(int(rng.integers(1, max_ops + 1))):
        n = len(lines)
        i, j = int(rng.integers(n)), int(rng.integers(n))
        op = int(rng.integers(10))
        if op == 0 and n > 1:
            del lines[i]
        elif op == 1:
            lines.insert(i, lines[i])
        elif op == 2:
            lines[i], lines[j] = lines[j], lines[i]
        elif op == 3:
            lines.insert(i, str(rng.choice(_TOKENS)).encode())
        elif op in (4, 5):
            toks = lines[i].split()
            if toks:
                toks[int(rng.integers(len(toks)))] = str(rng.choice(_TOKENS)).encode()
                lines[i] = b" ".join(toks)
        elif op == 6:
            joined = b"\n".join(lines)
            lines = joined[: int(rng.integers(len(joined) + 1))].split(b"\n")
        elif op == 7:
            joined = bytearray(b"\n".join(lines))
            if joined:
                joined[int(rng.integers(len(joined)))] = int(rng.integers(256))
            lines = bytes(joined).split(b"\n")
        elif op == 8:
            toks = lines[i].split()
            if toks:  # a number nudged: the kind of change a checksum must catch
                k = int(rng.integers(len(toks)))
                try:
                    toks[k] = repr(float(toks[k]) * float(rng.choice([-1.0, 10.0, 0.5, 1e6]))).encode()
                except ValueError:
                    pass
                lines[i] = b" ".join(toks)
        else:
            lines[i] = lines[i].replace(b" ", b"\r", 1) if rng.random() < 0.5 else lines[i] + b"\r"
    return b"\n".join(lines)


def _json_values(rng: np.random.Generator) -> Any:
    pool: list[Any] = [None, True, False, 0, 1, -1, 2, 10**12, -(10**12), 0.5, -0.5, 1e308, 1e-320, math.nan,
                       math.inf, -math.inf, "", "abc", "rbf", "gamma", "root", [], {}, [0, 10**12], [[0, 3]],
                       [1, 2, 3], {"type": "gamma"}, [[[[[[]]]]]], "x" * 1000, list(range(50))]
    return pool[int(rng.integers(len(pool)))]


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for k, v in enumerate(obj[:20]):
            out += _paths(v, prefix + (k,))
    return out


def mutate_json(obj: Any, rng: np.random.Generator, max_ops: int = 2) -> Any:
    """Structured mutations of JSON data: values replaced, keys dropped or added, numbers nudged."""
    obj = json.loads(json.dumps(obj))
    for _ in range(int(rng.integers(1, max_ops + 1))):
        paths = _paths(obj)
        path = paths[int(rng.integers(len(paths)))]
        if not path:
            continue
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        op = int(rng.integers(6))
        if op == 0:
            parent[key] = _json_values(rng)
        elif op == 1:
            del parent[key]
        elif op == 2 and isinstance(parent, dict):
            parent[f"extra{int(rng.integers(3))}"] = _json_values(rng)
        elif op == 3 and isinstance(parent, list):
            parent.insert(int(key), parent[key])
        elif op == 4 and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
            parent[key] = parent[key] * float(rng.choice([-1.0, 0.0, 10.0, 1.0 + 1e-9])) + float(rng.choice([0, 1]))
        else:
            parent[key] = [parent[key]] if rng.random() < 0.5 else {"v": parent[key]}
    return obj


# ---------------------------------------------------------------------------------------------- running
def run_case(family: Family, ctx: Any, seed: int, workdir: Path, timeout: float = 20.0) -> tuple[str, str]:
    """Run one case; returns (verdict, detail) with verdict one of "accepted", "library_error", "other",
    "hang", "silent"; ``detail`` says what happened (the exception's type and message)."""

    def alarm(signum, frame):
        raise Hang(f"case {seed} ran past {timeout} s")

    rng = np.random.default_rng(seed)
    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            outcome = family.case(ctx, rng, workdir)
        return "accepted", outcome
    except Hang as e:
        return "hang", str(e)
    except SilentChange as e:
        return "silent", str(e)
    except family.library_errors as e:
        return "library_error", f"{type(e).__name__}: {str(e)[:200]}"
    except Exception as e:  # noqa: BLE001 - every other exception is a finding
        tb = traceback.extract_tb(e.__traceback__)[-1]
        return "other", f"{type(e).__name__}: {str(e)[:200]} ({Path(tb.filename).name}:{tb.lineno})"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ---------------------------------------------------------------------------------------------- BVH
def _data(*parts: str) -> Path:
    from tests.conftest import require_data

    return require_data(*parts)


def _bvh_setup(workdir: Path) -> bytes:
    path = _data("mann-dog", "test", "D1_047_KAN01_001.bvh")
    lines = path.read_bytes().replace(b"\r\n", b"\n").split(b"\n")
    k = next(i for i, ln in enumerate(lines) if ln.startswith(b"Frames:"))
    return b"\n".join(lines[:k] + [b"Frames: 8", lines[k + 1]] + lines[k + 2:k + 10]) + b"\n"


def _check_motion_round_trip(m: Any, what: str) -> str:
    from skeleton.bvh import format_bvh, parse_bvh

    if not (np.isfinite(m.rotations).all() and np.isfinite(m.root_translation).all()):
        raise SilentChange(f"{what} accepted with non-finite values")
    try:
        text = format_bvh(m)
    except ValueError as e:
        return f"accepted; the writer refused it: {e}"
    back = parse_bvh(text, path="rewritten.bvh")  # a BVHError here is the writer writing what the reader refuses
    if back.num_frames != m.num_frames:
        raise SilentChange(f"rewritten {what} has {back.num_frames} frames, not {m.num_frames}")
    return "accepted"


def _bvh_case(base: bytes, rng: np.random.Generator, workdir: Path) -> str:
    from skeleton.bvh import parse_bvh

    m = parse_bvh(mutate_text(base, rng), path="fuzz.bvh")
    return _check_motion_round_trip(m, "BVH")


def _bvh_errors() -> tuple[type[BaseException], ...]:
    from skeleton import BVHError

    return (BVHError,)


# ---------------------------------------------------------------------------------------------- ASF/AMC
def _asf_setup(workdir: Path) -> tuple[bytes, bytes]:
    asf = _data("cmu", "35.asf").read_bytes().replace(b"\r\n", b"\n")
    lines = _data("cmu", "35_01.amc").read_bytes().replace(b"\r\n", b"\n").split(b"\n")
    starts = [i for i, ln in enumerate(lines) if ln.strip().isdigit()]
    return asf, b"\n".join(lines[: starts[4]]) + b"\n"


def _asf_case(base: tuple[bytes, bytes], rng: np.random.Generator, workdir: Path) -> str:
    from skeleton import read_asf_amc

    asf, amc = base
    which = int(rng.integers(3))
    if which in (0, 2):
        asf = mutate_text(asf, rng)
    if which in (1, 2):
        amc = mutate_text(amc, rng)
    (workdir / "fuzz.asf").write_bytes(asf)
    (workdir / "fuzz.amc").write_bytes(amc)
    m = read_asf_amc(workdir / "fuzz.asf", workdir / "fuzz.amc")
    return _check_motion_round_trip(m, "ASF/AMC")


def _asf_errors() -> tuple[type[BaseException], ...]:
    from skeleton import AcclaimError

    return (AcclaimError,)


# ---------------------------------------------------------------------------------------------- model files
@dataclass(frozen=True)
class _ModelBase:
    path: Path
    header: dict[str, Any]
    body: bytes
    state: dict[str, Any]
    spec: Any
    options: dict[str, Any]


def _model_setup(workdir: Path) -> _ModelBase:
    from hgplvm import HGPLVM
    from tests.hgplvm.helpers import toy_data, toy_tree

    model = HGPLVM(toy_tree(), toy_data(16), times=np.arange(16) / 16.0, sequences=np.repeat([0, 1], 8))
    model.fit(max_iter=3)
    path = workdir / "original.safetensors"
    model.save(path)
    return _ModelBase(path, *_split_file(path), {k: v.clone() for k, v in model.state_dict().items()}, model.spec,
                      dict(model.options))


def _split_file(path: Path) -> tuple[dict[str, Any], bytes]:
    """A safetensors file's JSON header and the tensor bytes after it."""
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), data[8 + n:]


def _mutated_config(text: str, rng: np.random.Generator, resign: bool, original: Path) -> str:
    """A JSON config mutated structurally (70 %) or as text; ``resign`` recomputes a checksum it holds over
    the original file's tensors, as a crafted file would."""
    from safetensors.torch import load_file

    from hgplvm.io import digest

    cfg: Any
    if rng.random() < 0.7:
        cfg = mutate_json(json.loads(text), rng)
        new_text = json.dumps(cfg, allow_nan=True)
    else:
        new_text = mutate_text(text.encode(), rng).decode("utf-8", "replace")
        try:
            cfg = json.loads(new_text)
        except (ValueError, RecursionError):
            cfg = None
    if resign and isinstance(cfg, dict) and isinstance(cfg.get("checksum"), str):
        cfg["checksum"] = digest(cfg, load_file(str(original)))
        new_text = json.dumps(cfg, allow_nan=True)
    return new_text


def _write_safetensors(path: Path, header: dict[str, Any], body: bytes) -> None:
    text = json.dumps(header).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + body)


def _compare(base: _ModelBase, model: Any) -> None:
    import torch

    if model.spec != base.spec or model.options != base.options:
        raise SilentChange("a corrupted file loaded with a different spec or options")
    state = model.state_dict()
    if set(state) != set(base.state):
        raise SilentChange("a corrupted file loaded with different tensors")
    for k, v in base.state.items():
        if state[k].dtype != v.dtype or not torch.equal(state[k], v):
            raise SilentChange(f"a corrupted file loaded with a different {k!r}")


def _check_usable(model: Any) -> str:
    """A crafted (re-signed) model that loads must give finite numbers or a library error when used."""
    import torch

    from hgplvm import NotPositiveDefiniteError

    try:
        with torch.no_grad():
            obj = float(model.log_joint())
            root = model.spec.roots[0]
            dec = model.decode(model.nodes[root].X[:2], root=root)
    except (NotPositiveDefiniteError, ValueError) as e:
        return f"accepted; refused when used: {type(e).__name__}: {str(e)[:100]}"
    if not math.isfinite(obj) or not torch.isfinite(dec.mean).all():
        raise SilentChange("a crafted model loads but gives NaN/inf without an error")
    return "accepted (crafted)"


def _header_case(base: _ModelBase, rng: np.random.Generator, workdir: Path, *, resign: bool) -> str:
    from hgplvm import HGPLVM

    header = json.loads(json.dumps(base.header))
    header["__metadata__"]["hgplvm"] = _mutated_config(header["__metadata__"]["hgplvm"], rng, resign, base.path)
    out = workdir / "fuzz.safetensors"
    _write_safetensors(out, header, base.body)
    model = HGPLVM.load(out)
    if resign:
        return _check_usable(model)
    _compare(base, model)
    return "accepted (unchanged)"


def _bytes_case(base: _ModelBase, rng: np.random.Generator, workdir: Path) -> str:
    from hgplvm import HGPLVM

    data = bytearray(base.path.read_bytes())
    op = int(rng.integers(5))
    out = workdir / "fuzz.safetensors"
    if op == 4:  # the safetensors header's own entries (dtype, shape, offsets)
        header = json.loads(json.dumps(base.header))
        entries = {k: v for k, v in header.items() if k != "__metadata__"}
        header.update(mutate_json(entries, rng, max_ops=1))
        _write_safetensors(out, header, base.body)
    else:
        for _ in range(int(rng.integers(1, 4))):
            if op == 0:  # a bit flip anywhere
                pos = int(rng.integers(len(data)))
                data[pos] ^= 1 << int(rng.integers(8))
            elif op == 1:  # a bit flip in the tensor data
                pos = len(data) - len(base.body) + int(rng.integers(len(base.body)))
                data[pos] ^= 1 << int(rng.integers(8))
            elif op == 2:  # a run of bytes overwritten
                pos = int(rng.integers(len(data)))
                data[pos:pos + 8] = bytes(rng.integers(0, 256, 8).tolist())[: len(data) - pos]
            else:  # truncated
                data = data[: int(rng.integers(len(data)))]
                break
        out.write_bytes(bytes(data))
    model = HGPLVM.load(out)
    _compare(base, model)
    return "accepted (unchanged)"


def _model_errors() -> tuple[type[BaseException], ...]:
    from hgplvm import ModelFileError

    return (ModelFileError,)


# ---------------------------------------------------------------------------------------------- tree specs
def _spec_setup(workdir: Path) -> list[dict[str, Any]]:
    from tests.hgplvm.helpers import toy_tree

    walk_run = {"nodes": [
        {"name": "arms", "columns": [[0, 3]], "latent_dim": 2},
        {"name": "legs", "columns": [3, [4, 6]], "latent_dim": 1, "kernel": "rbf+linear"},
        {"name": "walk", "children": ["arms", "legs"], "latent_dim": 2, "rows": [[0, 6]]},
        {"name": "run", "children": ["arms", "legs"], "latent_dim": 2, "rows": [[6, 12]], "noise": 0.01},
    ], "root_prior": "normal"}
    return [toy_tree().to_dict(), walk_run]


def _spec_case(base: list[dict[str, Any]], rng: np.random.Generator, workdir: Path) -> str:
    import torch

    from hgplvm import HGPLVM, TreeSpec

    d = base[int(rng.integers(len(base)))]
    text = json.dumps(mutate_json(d, rng)) if rng.random() < 0.7 else mutate_text(json.dumps(d).encode(), rng).decode(
        "utf-8", "replace")
    spec = TreeSpec.from_json(text)
    if TreeSpec.from_dict(spec.to_dict()) != spec:
        raise SilentChange("an accepted spec does not round-trip through to_dict")
    D = spec.num_columns
    if D > 64 or len(spec.nodes) > 30:
        return "accepted (large; not built)"
    N = 12
    Y = np.random.default_rng(0).standard_normal((N, D))
    try:
        model = HGPLVM(spec, Y, times=np.arange(N, dtype=float) if spec.root_prior == "gp_time" else None)
        with torch.no_grad():
            obj = float(model.log_joint())
    except ValueError as e:  # the spec does not fit 12 frames of this width: a clear library error
        return f"accepted; refused with data: {str(e)[:100]}"
    if not math.isfinite(obj):
        raise SilentChange("an accepted spec builds a model with a non-finite objective")
    return "accepted (built)"


def _spec_errors() -> tuple[type[BaseException], ...]:
    from hgplvm import SpecError

    return (SpecError,)


# ---------------------------------------------------------------------------------------------- dog bundles
@dataclass(frozen=True)
class _BundleBase:
    path: Path
    header: dict[str, Any]
    body: bytes
    layout: dict[str, Any]
    state: dict[str, Any]


def _bundle_setup(workdir: Path) -> _BundleBase:
    from estimators.dog import layout_to_dict, procedural_motions, train_dog_model

    model = train_dog_model(procedural_motions(2, duration=1.0, fps=20.0, seed=1), num_frames=24, max_iter=2,
                            latent_dims=1, seed=0)
    path = workdir / "dog.safetensors"
    model.save(path)
    return _BundleBase(path, *_split_file(path), layout_to_dict(model.layout),
                       {k: v.clone() for k, v in model.prior.state_dict().items()})


def _bundle_case(base: _BundleBase, rng: np.random.Generator, workdir: Path) -> str:
    import torch

    from estimators.dog import DogModel, layout_to_dict

    resign = rng.random() < 0.5
    header = json.loads(json.dumps(base.header))
    header["__metadata__"]["estimators"] = _mutated_config(header["__metadata__"]["estimators"], rng, resign,
                                                           base.path)
    out = workdir / "fuzz.safetensors"
    _write_safetensors(out, header, base.body)
    model = DogModel.load(out)
    state = model.prior.state_dict()
    if any(not torch.equal(state[k], v) for k, v in base.state.items()):
        raise SilentChange("a bundle whose layout header was mutated loaded a different prior")
    same = json.dumps(layout_to_dict(model.layout), sort_keys=True) == json.dumps(base.layout, sort_keys=True)
    if not resign and not same:
        raise SilentChange("a corrupted bundle loaded with a different layout")
    Y = model.training_features()[:2]
    rot, root = model.layout.from_features(Y)
    if not (torch.isfinite(rot).all() and torch.isfinite(root).all()):
        raise SilentChange("a crafted layout loads but decodes to NaN/inf")
    return "accepted" if same else "accepted (crafted)"


def _bundle_errors() -> tuple[type[BaseException], ...]:
    from estimators.dog import ModelBundleError
    from hgplvm import ModelFileError

    return (ModelBundleError, ModelFileError)


# ---------------------------------------------------------------------------------------------- CLI
class CLIRefused(Exception):
    """``estimators.cli.main`` exited 2: a one-line error for bad input (this family's "library error")."""


@dataclass
class _CLIBase:
    model: Path
    model_hash: str
    model_bytes: bytes
    joints: dict[str, bytes]  # suffix -> the bytes of a valid joints file of 3 frames
    clips: Path  # a folder with one short BVH clip


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cli_setup(workdir: Path) -> _CLIBase:
    import torch

    from estimators.cli import main
    from estimators.dog import DogModel, procedural_motions
    from skeleton import write_bvh

    model = workdir / "m.safetensors"
    with _quiet():
        code = main(["train", "--gaits", "2", "--gait-seconds", "1", "--frames", "24", "--iters", "2",
                     "--latent-dims", "1", "--out", str(model), "--no-progress", "--threads", "1"])
    torch.set_num_threads(1)
    assert code == 0, "the CLI fuzz family's tiny model did not train"
    sk = DogModel.load(model).skeleton
    clip = procedural_motions(1, duration=1.0, fps=10.0, seed=3)[0]
    X = clip.subsample(3).positions(include_end_sites=False)[:3]
    names = list(sk.names)
    joints: dict[str, bytes] = {}
    import io as _io

    buf = _io.BytesIO()
    np.savez(buf, joints=X, confidence=np.ones(X.shape[:2]), joint_names=np.array(names), fps=np.array(10.0))
    joints[".npz"] = buf.getvalue()
    header = ["time"] + [f"{n}_{a}" for n in names for a in "xyz"]
    rows = [",".join([f"{t / 10:.3f}"] + [f"{v:.6f}" for v in X[t].reshape(-1)]) for t in range(len(X))]
    joints[".csv"] = (",".join(header) + "\n" + "\n".join(rows) + "\n").encode()
    joints[".json"] = json.dumps({"joints": X.tolist(), "names": names, "fps": 10}).encode()
    clips = workdir / "clips"
    clips.mkdir()
    write_bvh(clips / "c.bvh", clip)
    return _CLIBase(model, _sha(model), model.read_bytes(), joints, clips)


class _quiet:
    """Capture stdout and stderr (``.out``, ``.err``)."""

    def __enter__(self) -> _quiet:
        import contextlib
        import io as _io

        self._o, self._e = _io.StringIO(), _io.StringIO()
        self._cm = [contextlib.redirect_stdout(self._o), contextlib.redirect_stderr(self._e)]
        for c in self._cm:
            c.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        for c in reversed(self._cm):
            c.__exit__(*exc)
        self.out, self.err = self._o.getvalue(), self._e.getvalue()


_BAD_NUMBERS = ["nan", "inf", "-inf", "1e300", "-1", "-0.5", "0", "abc", "", "99999999999999999999", "1e-320",
                "0x10", "1,2", "--"]
_BAD_JSON = ['{"starts": "a"}', '{"history": 0}', '{', '[1, 2]', '"text"', 'null', '{"nope": 1}',
             '{"fine_iter": -3}', '{"fine_iter": 1e300}', '{"lr": 0}', '{"hypotheses": 0}', '{"starts": 1.5}',
             '{"noise_floor": "abc"}', '{"lengthscale_prior": {"type": "gamma"}}', '{"init": 1}',
             '[' * 2000, '{"a": ' * 50 + '1' + '}' * 50, '{"sigma": NaN}', '{"free": "all"}']


def _mutate_file(data: bytes, suffix: str, rng: np.random.Generator) -> bytes:
    """Truncate, flip bits or change the shape of a joints file."""
    op = int(rng.integers(4))
    if op == 0:
        return data[: int(rng.integers(len(data)))]
    if op == 1:
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            i = int(rng.integers(len(b)))
            b[i] ^= 1 << int(rng.integers(8))
        return bytes(b)
    if op == 2 and suffix == ".npz":
        import io as _io

        with np.load(_io.BytesIO(data)) as f:
            arrays = {k: f[k] for k in f.files}
        key = str(rng.choice(sorted(arrays)))
        a = np.atleast_1d(arrays[key])
        arrays[key] = [a.reshape(-1), a[..., :1], a.astype(bool), a[:0], np.full(a.shape, np.nan)
                       if a.dtype.kind == "f" else a.astype(str), a * 1e300 if a.dtype.kind == "f" else a,
                       np.stack([a, a], -1)][int(rng.integers(7))]
        buf = _io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()
    if op == 2 and suffix == ".json":
        return json.dumps(mutate_json(json.loads(data), rng)).encode()
    return mutate_text(data, rng)


def _cli_argv(base: _CLIBase, rng: np.random.Generator, w: Path) -> tuple[list[str], list[Path]]:
    """A valid, cheap command line for one of train/fit/evaluate/sample, then 1 or 2 mutations of it."""
    cmd = str(rng.choice(["fit", "fit", "train", "evaluate", "sample"]))
    suffix = str(rng.choice([".npz", ".csv", ".json"])) if cmd != "sample" else ".npz"
    joints = w / f"joints{suffix}"
    joints.write_bytes(base.joints[suffix])
    m = str(base.model)
    if cmd == "fit":
        outs = [w / "out.npz", w / "out.bvh"]
        argv = ["fit", "--model", m, "--joints", str(joints), "--out", str(outs[0]), "--bvh", str(outs[1]),
                "--fps", "10", "--smoothness", "0", "--options", '{"fine_iter": 2, "starts": 1, "hypotheses": 1}']
    elif cmd == "train":
        outs = [w / "new.safetensors"]
        argv = ["train", "--out", str(outs[0]), "--gaits", "1", "--gait-seconds", "0.5", "--frames", "8",
                "--iters", "1", "--latent-dims", "1", "--lengthscale-floor", "0.3", "--checkpoint-every", "0",
                "--options", '{"noise_floor": 1e-5}', "--tree", "flat"]
    elif cmd == "evaluate":
        outs = [w / "eval.json"]
        argv = ["evaluate", "--model", m, "--clips", str(base.clips), "--json", str(outs[0]), "--every", "10",
                "--seeds", "0", "--methods", "raw,nn", "--noise", "clean", "--fit-options", '{"fine_iter": 1}']
    else:
        outs = [w / "samples.npz", w / "summary.json"]
        argv = ["sample", m, str(joints), "--out", str(outs[0]), "--summary", str(outs[1]), "--frames", "0",
                "--steps", "3", "--walkers", "28", "--burn", "0", "--sigma", "0.02", "0.02", "0.04"]
    argv += ["--no-progress", "--threads", "1"] if cmd != "sample" else ["--no-progress", "--threads", "1"]
    for _ in range(int(rng.integers(1, 3))):
        op = int(rng.integers(4))
        flags = [i for i, a in enumerate(argv) if a.startswith("--") and i + 1 < len(argv)
                 and not argv[i + 1].startswith("--")]
        i = flags[int(rng.integers(len(flags)))] + 1
        if op == 0:  # a number (or anything) replaced by a bad number
            argv[i] = str(rng.choice(_BAD_NUMBERS))
        elif op == 1:  # a JSON option malformed, of the wrong type or with unknown keys
            js = [k + 1 for k, a in enumerate(argv) if a in ("--options", "--fit-options", "--tree", "--noise")]
            argv[js[int(rng.integers(len(js)))] if js else i] = str(rng.choice(_BAD_JSON))
        elif op == 2:  # a path: a folder, '', the model itself, a missing file, an input
            ps = [k + 1 for k, a in enumerate(argv) if a in ("--out", "--bvh", "--json", "--summary", "--model",
                                                               "--joints", "--clips")]
            if cmd == "sample":
                ps += [1, 2]
            k = ps[int(rng.integers(len(ps)))]
            # (train reads no model: its --out may replace one, as asked)
            argv[k] = str(rng.choice([str(w), "", str(joints) if cmd == "train" else m, str(w / "missing.npz"),
                                      str(joints), str(base.clips), str(w / "no" / "such" / "dir" / "x.npz")]))
        else:  # the joints file mutated
            joints.write_bytes(_mutate_file(base.joints[suffix], suffix, rng))
    return argv, outs


def _check_outputs(outs: list[Path], code: int) -> None:
    from skeleton import read_bvh

    for o in outs:
        if not o.is_file():
            continue
        try:
            if o.suffix == ".npz":
                with np.load(o) as f:
                    [f[k] for k in f.files]
            elif o.suffix == ".json":
                json.loads(o.read_text())
            elif o.suffix == ".bvh":
                read_bvh(o)
            elif o.suffix == ".safetensors":
                from estimators.dog import DogModel

                DogModel.load(o)
        except Exception as e:  # noqa: BLE001
            raise AssertionError(f"exit {code} left an unreadable output {o.name}: {type(e).__name__}: {e}") from None


def _cli_case(base: _CLIBase, rng: np.random.Generator, workdir: Path) -> str:
    import contextlib
    import shutil

    import torch

    from estimators.cli import main

    w = workdir / "case"
    shutil.rmtree(w, ignore_errors=True)
    w.mkdir()
    argv, outs = _cli_argv(base, rng, w)
    code: Any
    try:
        with _quiet() as q, contextlib.chdir(w):  # a mutated output path may be relative: it lands in w
            code = main(argv)
    except SystemExit as e:  # argparse: bad value of an option (exit 2, usage on stderr)
        code = e.code
    finally:
        torch.set_num_threads(1)
    if _sha(base.model) != base.model_hash:
        base.model.write_bytes(base.model_bytes)  # for the next cases
        raise SilentChange(f"the model file changed: {argv}")
    if "unexpected Hang" in q.err:
        raise Hang(q.err.strip()[-200:])
    if "Traceback" in q.err:
        raise AssertionError(f"a traceback without --debug: {q.err.strip()[-300:]} ({argv})")
    left = sorted(p.name for p in list(w.iterdir()) + list(base.model.parent.iterdir()) if ".tmp" in p.name)
    if left:
        raise AssertionError(f"temporary files left: {left} ({argv})")
    _check_outputs(outs, code)
    if code == 0:
        return "accepted (exit 0)"
    if code == 2:
        raise CLIRefused(q.err.strip().splitlines()[-1] if q.err.strip() else "exit 2")
    raise AssertionError(f"exit {code}: {q.err.strip()[-300:]} ({argv})")


def _cli_errors() -> tuple[type[BaseException], ...]:
    return (CLIRefused,)


def _family(name: str, errors: Callable[[], tuple[type[BaseException], ...]], setup: Callable[[Path], Any],
            case: Callable[[Any, np.random.Generator, Path], str], description: str) -> Family:
    return Family(name, errors(), setup, case, description)


def families() -> dict[str, Family]:
    """Every family by name (built on call: the library error types are imported here)."""
    return {
        "bvh": _family("bvh", _bvh_errors, _bvh_setup, _bvh_case,
                       "a real MANN clip (8 frames): line, token and byte mutations; accepted motions are "
                       "written and read back"),
        "asf_amc": _family("asf_amc", _asf_errors, _asf_setup, _asf_case,
                           "CMU 35.asf and 4 frames of 35_01.amc, either or both mutated"),
        "model_header": _family("model_header", _model_errors, _model_setup,
                                lambda b, r, w: _header_case(b, r, w, resign=False),
                                "a saved model's JSON config mutated (structured or as text), checksum kept: "
                                "accepted only if unchanged"),
        "model_header_crafted": _family("model_header_crafted", _model_errors, _model_setup,
                                        lambda b, r, w: _header_case(b, r, w, resign=True),
                                        "the same with the checksum recomputed (a crafted file): accepted "
                                        "models must give finite numbers or a library error when used"),
        "model_bytes": _family("model_bytes", _model_errors, _model_setup, _bytes_case,
                               "a saved model's bytes: bit flips, overwritten runs, truncation, the "
                               "safetensors header's entries: accepted only if unchanged"),
        "dog_bundle": _family("dog_bundle", _bundle_errors, _bundle_setup, _bundle_case,
                              "a tiny dog model's skeleton/layout header mutated, its checksum kept or "
                              "recomputed: unchanged, or a layout that decodes to finite poses"),
        "treespec": _family("treespec", _spec_errors, _spec_setup, _spec_case,
                            "tree-spec JSON mutated; accepted specs round-trip and build a model (or a "
                            "ValueError) on 12 random frames"),
        "cli": _family("cli", _cli_errors, _cli_setup, _cli_case,
                       "hgplvm fit/train/evaluate/sample in-process (estimators.cli.main) with mutated numbers, "
                       "JSON options, paths and joints files (.npz/.csv/.json): exit 0 or 2 only, no traceback, "
                       "the model file unchanged, no temporary or unreadable output left"),
    }


#: Family names, in the order the bench prints them.
FAMILIES = ("bvh", "asf_amc", "model_header", "model_header_crafted", "model_bytes", "dog_bundle", "treespec",
            "cli")
