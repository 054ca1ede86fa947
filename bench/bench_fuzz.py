"""Mutation fuzzing, the long run: every family of :mod:`tests.fuzz_cases`, many seeded cases each.

Prints, per family, the cases tried, how many were accepted, refused with a library error, raised another
exception, hung (ran past ``--timeout`` seconds) or loaded a corrupted model with changed values
("silent"), and the seconds taken; then the first few findings of each family with their seeds, which
``tests.fuzz_cases.run_case`` replays. The exit status is 1 when there is any finding.

Run: ``python bench/bench_fuzz.py --cases 1000`` (``--families bvh,model_bytes`` for some; ``--seed`` moves the
seed range). A family is a function pair in ``tests/fuzz_cases.py``; new ones go there. The ``cli`` family
runs ``estimators.cli.main`` in-process: its "library" column counts exit 2 (a one-line error), "other" an
exit 1 or 130, a traceback without ``--debug``, a temporary or unreadable output left behind, and "silent" a
changed model file.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

from tests.fuzz_cases import FAMILIES, families, run_case

__all__ = ["main", "run_family"]

_VERDICTS = ("accepted", "library_error", "other", "hang", "silent")


def run_family(name: str, cases: int, seed: int = 0, timeout: float = 30.0) -> tuple[dict[str, int], list[str], float]:
    """Counts by verdict, the findings (``"seed: verdict: detail"``) and the seconds for one family."""
    fam = families()[name]
    counts = dict.fromkeys(_VERDICTS, 0)
    findings: list[str] = []
    with tempfile.TemporaryDirectory(prefix=f"fuzz_{name}_") as tmp:
        work = Path(tmp)
        ctx = fam.setup(work)
        start = time.perf_counter()
        for s in range(seed, seed + cases):
            verdict, detail = run_case(fam, ctx, s, work, timeout=timeout)
            counts[verdict] += 1
            if verdict not in ("accepted", "library_error"):
                findings.append(f"seed {s}: {verdict}: {detail}")
        secs = time.perf_counter() - start
    return counts, findings, secs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=1000, help="cases per family")
    ap.add_argument("--families", default=",".join(FAMILIES), help=f"comma-separated, from {','.join(FAMILIES)}")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds after which a case counts as a hang")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    names = [n for n in args.families.split(",") if n]
    unknown = sorted(set(names) - set(FAMILIES))
    if unknown:
        ap.error(f"unknown families {unknown}; choose from {list(FAMILIES)}")
    print(f"# bench_fuzz: {args.cases} cases per family, seeds {args.seed}..{args.seed + args.cases - 1}, "
          f"timeout {args.timeout:g} s, torch threads 1, {platform.python_version()}, load {os.getloadavg()[0]:.2f}")
    print(f"{'family':<22}{'cases':>7}{'accepted':>10}{'library':>9}{'other':>7}{'hangs':>7}{'silent':>8}{'s':>8}")
    all_findings: dict[str, list[str]] = {}
    for name in names:
        counts, findings, secs = run_family(name, args.cases, args.seed, args.timeout)
        print(f"{name:<22}{args.cases:>7}{counts['accepted']:>10}{counts['library_error']:>9}{counts['other']:>7}"
              f"{counts['hang']:>7}{counts['silent']:>8}{secs:>8.1f}", flush=True)
        if findings:
            all_findings[name] = findings
    for name, findings in all_findings.items():
        print(f"\n{name}: {len(findings)} findings")
        for f in findings[:10]:
            print("  " + f)
    return 1 if all_findings else 0


if __name__ == "__main__":
    raise SystemExit(main())
