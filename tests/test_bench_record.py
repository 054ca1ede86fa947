"""bench/_record.py: the machine's paths in a results record become the repository's conventions."""

from __future__ import annotations

from bench._record import ROOT, portable


def test_portable_rewrites_machine_paths_only():
    shared = ROOT.parent / "shared" / "data" / "x.bvh"
    cmd = (f"python bench/b.py --model /some/machine/models/dog.safetensors --clips {shared} "
           f"--json {ROOT / 'bench' / 'results' / 'r.json'} --fit-options {{\"a\": 1}} mm/frame^2 a / b $M")
    assert portable(cmd) == ("python bench/b.py --model runs/dog.safetensors --clips ../shared/data/x.bvh "
                             "--json bench/results/r.json --fit-options {\"a\": 1} mm/frame^2 a / b $M")
    rec = {"model": "/m/v.safetensors", "n": 3, "list": ["../shared/data", "/m/a.json"], "none": None}
    assert portable(rec) == {"model": "runs/v.safetensors", "n": 3, "list": ["../shared/data", "runs/a.json"],
                             "none": None}
