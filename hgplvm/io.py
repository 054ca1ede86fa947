"""Saving and loading: one safetensors file with the JSON config in its header. No pickle.

The file holds every parameter and buffer of the model (latents, raw hyperparameters, the standardised
training data and its centring/scaling), and a JSON config under the header key ``"hgplvm"``: format name
and version, the tree spec, the model options, the data shape and dtype, and a checksum. Saving writes to a
temporary file beside the target and renames it, so a failed save never leaves a half-written model, and it
refuses a model that could not be loaded back (a non-finite parameter).

What loading checks (anything wrong is a :class:`ModelFileError` naming the file and the field)
-----------------------------------------------------------------------------------------------
- the safetensors container (truncated, garbage, a header nested too deeply or too large);
- the config against a schema: only the keys of :data:`CONFIG_KEYS`, each of its type and range (frames
  and columns positive integers, a known dtype, a boolean ``has_times``), the spec through
  :meth:`hgplvm.TreeSpec.from_dict` with the column and row indices bounded by the data's width and height
  *before* any index set is built, the options through :func:`hgplvm.model.check_options` (known names,
  types, finite ranges, complete hyperprior configs);
- the checksum: SHA-256 over the canonical config (without the checksum) and every tensor's name, dtype,
  shape and bytes (:func:`digest`); a bit flipped anywhere in the data or the config is refused;
- every tensor present, of the dtype and shape the config implies, every floating tensor finite, and the
  constraint bounds and hyperprior parameters stored equal to the ones the options build.

Files without a checksum (written before it existed, format version 1 as now) load with a
:class:`ModelFileWarning`: every other check still applies, refusing them would orphan every model trained
before (the baseline models behind ``bench/RESULTS.md`` among them), and saving such a model again adds
the checksum. ``load(..., require_checksum=True)`` refuses them instead.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .atomic import atomic_write

if TYPE_CHECKING:
    from .model import HGPLVM

__all__ = ["ModelFileError", "ModelFileWarning", "save", "load", "digest", "to_safetensors", "FORMAT",
           "FORMAT_VERSION", "CONFIG_KEYS"]

FORMAT = "hgplvm"
FORMAT_VERSION = 1
_DTYPES = {"float64": torch.float64, "float32": torch.float32}

#: The keys a config may hold, and whether each is required. A module that saves more with the model adds
#: its key here (and checks its value where it reads it).
CONFIG_KEYS: dict[str, bool] = {
    "format": True, "version": True, "spec": True, "options": True, "num_frames": True, "num_columns": True,
    "dtype": True, "has_times": False, "checksum": False,
}
#: Bounds on what a config may declare (frames, columns) and on the config text itself (characters).
MAX_FRAMES = 10**8
MAX_CONFIG_CHARS = 16 * 2**20
_CHECKSUM = re.compile(r"sha256:[0-9a-f]{64}")


class ModelFileError(ValueError):
    """A model file could not be read: corrupt, truncated, foreign or inconsistent."""


class ModelFileWarning(UserWarning):
    """A model file was read, but could not be fully verified (it carries no checksum)."""


def _canonical(cfg: Mapping[str, Any]) -> bytes:
    return json.dumps({k: v for k, v in cfg.items() if k != "checksum"}, sort_keys=True,
                      separators=(",", ":"), allow_nan=True).encode()


def digest(config: Mapping[str, Any] | None, tensors: Mapping[str, torch.Tensor]) -> str:
    """``"sha256:<hex>"`` of a config (canonical JSON, its ``"checksum"`` key left out) and tensors.

    Every tensor enters with its name, dtype and shape, then its bytes, in sorted order of names; so a
    relabelled dtype, a renamed or reshaped tensor and a flipped bit all change the digest.
    """
    h = hashlib.sha256()
    h.update(b"hgplvm-digest-1\0")
    if config is not None:
        h.update(_canonical(config))
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(f"\0{k}\0{str(t.dtype).removeprefix('torch.')}\0{list(t.shape)}\0".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


def _config(model: HGPLVM) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "spec": model.spec.to_dict(),
        "options": model.options,
        "num_frames": model.num_frames,
        "num_columns": model.num_columns,
        "dtype": str(model.dtype).removeprefix("torch."),
        "has_times": model._times is not None,
    }


def _nonfinite(tensors: Mapping[str, torch.Tensor], expected: Mapping[str, torch.Tensor] | None = None) -> str | None:
    """The first floating tensor with NaN/inf (constraint bounds may be inf where the expected one is)."""
    for k, t in tensors.items():
        if not t.is_floating_point():
            continue
        ok = torch.isfinite(t)
        if expected is not None and k in expected and _is_fixed(k):
            ok = ok | (t == expected[k])
        if not ok.all():
            return k
    return None


def _is_fixed(key: str) -> bool:
    """Tensors the options determine: constraint bounds and hyperprior parameters."""
    return "_constraint." in key or "_prior." in key


def save(model: HGPLVM, path: str | os.PathLike[str]) -> None:
    """Write ``model`` to ``path`` atomically (temporary file + rename), with a checksum in its config.

    Raises
    ------
    ValueError
        When a parameter is NaN or inf (such a model could not be loaded back); nothing is written.
    """
    from safetensors.torch import save_file

    tensors, meta = to_safetensors(model, path)
    with atomic_write(path) as tmp:  # Ctrl-C in here waits until the file is complete (hgplvm.atomic)
        save_file(tensors, str(tmp), metadata=meta)


def to_safetensors(model: HGPLVM, path: str | os.PathLike[str] = "model") -> tuple[dict[str, torch.Tensor],
                                                                                  dict[str, str]]:
    """The tensors and header metadata (config with its checksum) :func:`save` writes, for a caller that
    adds its own header keys and writes the file once; ``path`` names the file in errors."""
    # copies in contiguous CPU memory, not views of the live parameters: safetensors reads them through raw
    # pointers, and nothing (an optimiser step, a restored best state) may change them under the writer
    tensors = {k: v.detach().to("cpu", copy=True).contiguous() for k, v in model.state_dict().items()}
    bad = _nonfinite({k: v for k, v in tensors.items() if not _is_fixed(k)})
    if bad is not None:
        raise ValueError(f"not saving {path}: tensor {bad!r} of the model contains NaN or inf")
    cfg = json.loads(json.dumps(_config(model)))  # what load will see (tuples -> lists)
    from .encoder import HEADER_KEY, encoder_tensors

    enc_tensors, enc_configs = encoder_tensors(model)  # amortised-inference encoders (hgplvm.encoder)
    tensors.update(enc_tensors)
    cfg["checksum"] = digest(cfg, tensors)
    meta = {FORMAT: json.dumps(cfg)}
    if enc_configs:
        meta[HEADER_KEY] = json.dumps(enc_configs)
    return tensors, meta


def read_config(path: str | os.PathLike[str], meta: Mapping[str, str]) -> dict[str, Any]:
    """The parsed JSON config of a model file's header metadata, its top-level schema checked."""
    if FORMAT not in meta:
        raise ModelFileError(f"{path}: safetensors file without an hgplvm config header")
    text = meta[FORMAT]
    if not isinstance(text, str) or len(text) > MAX_CONFIG_CHARS:
        raise ModelFileError(f"{path}: config header larger than {MAX_CONFIG_CHARS} characters")
    try:
        cfg = json.loads(text)
    except RecursionError:
        raise ModelFileError(f"{path}: corrupt config header (nested too deeply)") from None
    except ValueError as e:  # JSONDecodeError, or an integer with too many digits
        raise ModelFileError(f"{path}: corrupt config header ({e})") from None
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        fmt = cfg.get("format") if isinstance(cfg, dict) else type(cfg).__name__
        raise ModelFileError(f"{path}: not an hgplvm model (format {fmt!r:.40})")
    if cfg.get("version") != FORMAT_VERSION or isinstance(cfg.get("version"), bool):
        raise ModelFileError(f"{path}: model format version {cfg.get('version')!r:.40}; this library reads "
                             f"{FORMAT_VERSION}")
    unknown = sorted(set(cfg) - set(CONFIG_KEYS))
    if unknown:
        raise ModelFileError(f"{path}: unknown config keys {unknown[:5]}; allowed: {sorted(CONFIG_KEYS)}")
    missing = sorted(k for k, req in CONFIG_KEYS.items() if req and k not in cfg)
    if missing:
        raise ModelFileError(f"{path}: config lacks {missing}")
    return cfg


def _check_config(path: Path, cfg: dict[str, Any]) -> tuple[Any, dict[str, Any], int, int, torch.dtype, bool]:
    from .model import check_options
    from .spec import TreeSpec

    def bad(field: str, why: str) -> ModelFileError:
        return ModelFileError(f"{path}: config field {field!r} {why}, got {cfg.get(field)!r:.60}")

    N, D = cfg["num_frames"], cfg["num_columns"]
    if isinstance(N, bool) or not isinstance(N, int) or not 1 <= N <= MAX_FRAMES:
        raise bad("num_frames", f"must be an integer in [1, {MAX_FRAMES}]")
    from .spec import MAX_INDICES

    if isinstance(D, bool) or not isinstance(D, int) or not 1 <= D <= MAX_INDICES:
        raise bad("num_columns", f"must be an integer in [1, {MAX_INDICES}]")
    if not isinstance(cfg["dtype"], str) or cfg["dtype"] not in _DTYPES:
        raise bad("dtype", f"must be one of {sorted(_DTYPES)}")
    has_times = cfg.get("has_times", False)
    if not isinstance(has_times, bool):
        raise bad("has_times", "must be true or false")
    if not isinstance(cfg["spec"], dict):
        raise bad("spec", "must be a mapping")
    try:
        spec = TreeSpec.from_dict(cfg["spec"], num_columns=D, num_rows=N)
        spec.validate_columns(D)
        spec.validate_rows(N)
    except ValueError as e:
        raise ModelFileError(f"{path}: invalid spec in the config ({e})") from None
    except RecursionError:
        raise ModelFileError(f"{path}: invalid spec in the config (nested too deeply)") from None
    if not isinstance(cfg["options"], dict):
        raise bad("options", "must be a mapping")
    try:
        options = check_options(cfg["options"])
    except ValueError as e:
        raise ModelFileError(f"{path}: invalid options in the config ({e})") from None
    return spec, options, N, D, _DTYPES[cfg["dtype"]], has_times


def load(path: str | os.PathLike[str], *, device: torch.device | str | None = None,
         require_checksum: bool = False) -> HGPLVM:
    """Read a model written by :func:`save`.

    Parameters
    ----------
    path
        The file.
    device
        Where the model goes (the file is read on the CPU).
    require_checksum
        Refuse a file without a checksum (by default it loads with a :class:`ModelFileWarning`; see the
        module notes).

    Raises
    ------
    FileNotFoundError
        No file at ``path``.
    ModelFileError
        Anything wrong with the file (see the module notes), naming the file and what is wrong.
    """
    from safetensors import SafetensorError, safe_open

    from .model import HGPLVM

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no model file at {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError, OverflowError, MemoryError) as e:
        raise ModelFileError(f"{path}: not a readable safetensors model file ({str(e)[:200]})") from None
    cfg = read_config(path, meta)
    _check_checksum(path, cfg, tensors, require_checksum)
    spec, options, N, D, dtype, has_times = _check_config(path, cfg)
    enc_tensors = {k: tensors.pop(k) for k in list(tensors) if k.startswith("encoder.")}

    def check_tensor(k: str, dt: torch.dtype, shape: tuple[int, ...]) -> torch.Tensor:
        return _checked_tensor(path, tensors, k, dt, shape)

    Yn = check_tensor("Yn", dtype, (N, D))
    if not torch.isfinite(Yn).all():
        raise ModelFileError(f"{path}: tensor 'Yn' contains NaN or inf")
    kwargs: dict[str, Any] = {}
    if has_times:
        kwargs["times"] = check_tensor("times", dtype, (N,))
    elif "times" in tensors:
        raise ModelFileError(f"{path}: the file has time stamps but its config says it has none")
    if "sequences" in tensors:
        kwargs["sequences"] = check_tensor("sequences", torch.int64, (N,)).numpy()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "leaves never move": said when the model was trained
            model = HGPLVM(spec, Yn, init="none", dtype=dtype, device=device, **kwargs, **options)
    except (ValueError, TypeError, RuntimeError, IndexError, KeyError, OverflowError) as e:
        raise ModelFileError(f"{path}: stored data do not fit the stored spec ({str(e)[:300]})") from None
    _check_state(path, tensors, model.state_dict())
    try:
        model.load_state_dict({k: t.to(device=model.device) for k, t in tensors.items()})
    except (RuntimeError, ValueError) as e:
        raise ModelFileError(f"{path}: tensors do not fit the model ({str(e)[:300]})") from None
    _load_encoders(model, path, meta, enc_tensors)
    return model


def _checked_tensor(path: Path, tensors: Mapping[str, torch.Tensor], k: str, dt: torch.dtype,
                    shape: tuple[int, ...]) -> torch.Tensor:
    """``tensors[k]``, which must be there with dtype ``dt`` and ``shape``."""
    if k not in tensors:
        raise ModelFileError(f"{path}: tensor {k!r} is missing")
    t = tensors[k]
    if t.dtype != dt:
        raise ModelFileError(f"{path}: tensor {k!r} has dtype {t.dtype}, expected {dt}")
    if tuple(t.shape) != shape:
        raise ModelFileError(f"{path}: tensor {k!r} has shape {tuple(t.shape)}, expected {shape}")
    return t


def _check_state(path: Path, tensors: dict[str, torch.Tensor], expected: Mapping[str, torch.Tensor]) -> None:
    """The file's tensors against the state dict of a model built from its config: the same names, dtypes
    and shapes, finite values, the fixed ones (constraint bounds, prior parameters) equal to what the
    config gives, a positive ``Y_scale``. Fixed floating tensors are cast to the model's dtype in place."""
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ModelFileError(f"{path}: tensors do not match the spec (missing {missing[:5]}, unexpected {unexpected[:5]})")
    for k, v in expected.items():
        t = tensors.get(k)
        if _is_fixed(k) and t is not None and t.is_floating_point() and v.is_floating_point():
            # constraint bounds and prior parameters: gpytorch keeps them in torch's default dtype, but a
            # model moved with ``.to(dtype)`` (and back) saves them in its own; their values are checked below
            tensors[k] = t.to(v.dtype)
        _checked_tensor(path, tensors, k, v.dtype, tuple(v.shape))
    bad = _nonfinite(tensors, expected)
    if bad is not None:
        raise ModelFileError(f"{path}: tensor {bad!r} contains NaN or inf")
    for k, v in expected.items():
        if _is_fixed(k) and not torch.equal(tensors[k], v.cpu()):
            raise ModelFileError(f"{path}: tensor {k!r} ({tensors[k].flatten()[:3].tolist()}) differs from what the "
                                 f"config's options give ({v.flatten()[:3].tolist()})")
    if not (tensors["Y_scale"] > 0).all():
        raise ModelFileError(f"{path}: tensor 'Y_scale' has an entry <= 0")


def _check_checksum(path: Path, cfg: Mapping[str, Any], tensors: Mapping[str, torch.Tensor],
                    require_checksum: bool) -> None:
    """The config's checksum against the data: a mismatch or a malformed one is an error; none at all is
    a :class:`ModelFileWarning` (an error with ``require_checksum``)."""
    checksum = cfg.get("checksum")
    if checksum is None:
        if require_checksum:
            raise ModelFileError(f"{path}: the model file has no checksum (saved by an older version); "
                                 "load and save it again to add one")
        warnings.warn(f"{path}: the model file has no checksum (saved by an older version); its data cannot be "
                      "verified: load and save it again to add one", ModelFileWarning, stacklevel=3)
    elif not isinstance(checksum, str) or not _CHECKSUM.fullmatch(checksum):
        raise ModelFileError(f"{path}: config field 'checksum' must be 'sha256:' and 64 hex digits")
    elif digest(cfg, tensors) != checksum:
        raise ModelFileError(f"{path}: checksum mismatch: the file is corrupt (its data or config changed after "
                             "it was saved)")


def _load_encoders(model: HGPLVM, path: Path, meta: Mapping[str, str], tensors: dict[str, torch.Tensor]) -> None:
    """Attach the file's encoders (:mod:`hgplvm.encoder`); a file without any loads as before."""
    from .encoder import HEADER_KEY, restore_encoders

    if HEADER_KEY not in meta and not tensors:
        return
    try:
        restore_encoders(model, json.loads(meta.get(HEADER_KEY, "{}")), tensors)
    except (json.JSONDecodeError, ValueError) as e:
        raise ModelFileError(f"{path}: {str(e)[:300]}") from None

