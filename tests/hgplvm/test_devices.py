"""``model.to(...)`` moves every tensor of an HGPLVM (parameters, data, index tensors) and drops the
cached posteriors; the index tensors are not in the saved file."""

from __future__ import annotations

import numpy as np
import torch

from hgplvm import HGPLVM, TreeSpec
from tests.hgplvm.helpers import toy_data


def _two_roots() -> TreeSpec:
    return TreeSpec.from_dict({"nodes": [
        {"name": "upper", "columns": [[0, 3]], "latent_dim": 2},
        {"name": "lower", "columns": [[3, 7]], "latent_dim": 1},
        {"name": "a", "children": ["upper", "lower"], "latent_dim": 2, "rows": [[0, 20]]},
        {"name": "b", "children": ["upper", "lower"], "latent_dim": 2, "rows": [[20, 40]]},
    ]})


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Every tensor held by ``module`` or its submodules, registered or a plain attribute (dict values too)."""
    out: dict[str, torch.Tensor] = {}
    for mname, m in module.named_modules():
        for k, v in vars(m).items():
            if k in ("_parameters", "_buffers"):
                out.update({f"{mname}.{n}": t for n, t in v.items() if t is not None})
            elif isinstance(v, torch.Tensor):
                out[f"{mname}.{k}"] = v
            elif isinstance(v, dict):
                out.update({f"{mname}.{k}[{n}]": t for n, t in v.items() if isinstance(t, torch.Tensor)})
    return out


def test_to_moves_every_tensor_and_round_trips_the_dtype(tmp_path):
    model = HGPLVM(_two_roots(), toy_data(40))
    model.posteriors()  # fill the cache: it must not survive a move
    assert model.node_rows("a").tolist() == list(range(20)) and model.node_rows("upper") is None
    assert model.leaf_columns("lower").tolist() == [3, 4, 5, 6]
    before = _tensors(model)
    assert any("_rows" in k for k in before) and any("_cols" in k for k in before)
    model.to("meta")
    moved = _tensors(model)
    assert moved.keys() == before.keys()
    assert {k for k, t in moved.items() if t.device.type != "meta"} == set()
    assert model._cache is None
    # dtype: float tensors change, index tensors stay int64; a round trip gives the same numbers
    m32 = HGPLVM(_two_roots(), toy_data(40))
    ref = m32.log_joint().item()
    m32.to(torch.float32)
    assert {t.dtype for k, t in _tensors(m32).items() if t.is_floating_point()} == {torch.float32}
    assert m32.leaf_columns("upper").dtype == torch.int64 and m32.node_rows("b").dtype == torch.int64
    m32.to(torch.float64)
    assert np.isclose(m32.log_joint().item(), ref, rtol=1e-5)
    # and the moved model saves a file that loads (its constraint bounds are float64 now)
    m32.save(tmp_path / "moved.safetensors")
    assert np.isclose(HGPLVM.load(tmp_path / "moved.safetensors").log_joint().item(), m32.log_joint().item(), rtol=1e-12)
    # the index tensors are derived from the spec: not saved
    HGPLVM(_two_roots(), toy_data(40)).save(tmp_path / "m.safetensors")
    back = HGPLVM.load(tmp_path / "m.safetensors")
    assert not [k for k in back.state_dict() if "_rows" in k or "_cols" in k]
    assert back.node_rows("b").tolist() == list(range(20, 40))
