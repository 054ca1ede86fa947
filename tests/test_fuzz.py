"""Mutation fuzzing of every reader (issue #19): mutated BVH, ASF/AMC, model files (JSON config and bytes)
and tree-spec JSON raise only the library's own errors, never hang, and never load a corrupted model with
changed values; mutated command lines of ``hgplvm`` exit 0 or 2 with no traceback, the model unchanged. Seeded (hypothesis draws the seeds of :mod:`tests.fuzz_cases`, derandomised), a few
seconds per family; ``bench/bench_fuzz.py`` runs the same families longer and counts."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz_cases import FAMILIES, families, run_case

_EXAMPLES = {"bvh": 60, "asf_amc": 40, "model_header": 40, "model_header_crafted": 30, "model_bytes": 60,
             "dog_bundle": 30, "treespec": 50, "cli": 15}


@pytest.fixture(scope="module")
def contexts(tmp_path_factory):
    made: dict = {}

    def get(name: str):
        if name not in made:
            fam = families()[name]
            work = tmp_path_factory.mktemp(f"fuzz_{name}")
            made[name] = (fam, fam.setup(work), work)
        return made[name]

    return get


@pytest.mark.parametrize("name", FAMILIES)
def test_mutated_inputs_give_only_library_errors(contexts, name):
    fam, ctx, work = contexts(name)
    seen: dict[str, int] = {}

    @settings(max_examples=_EXAMPLES[name], derandomize=True, deadline=None, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(seed=st.integers(0, 2**32 - 1))
    def check(seed):
        verdict, detail = run_case(fam, ctx, seed, work, timeout=20.0)
        seen[verdict] = seen.get(verdict, 0) + 1
        assert verdict in ("accepted", "library_error"), f"{name} seed {seed}: {verdict}: {detail}"

    check()
    # the mutations reach the checks: most cases are refused, and some are accepted
    assert seen.get("library_error", 0) > seen.get("accepted", 0) > 0 or name == "model_bytes", seen
