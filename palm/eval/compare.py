"""Paired comparison of two palm-eval runs on the same seeds: `python -m palm.eval.compare A B`.

Each argument is a palm-eval output folder or its results.json, or several of them joined by commas
(`A1,A2`: runs over other seeds, such as 0-99 and 100-199, pooled into one). For every condition both runs
have, the seeds both ran are paired: per seed, subtasks completed in B minus in A. The mean of
those differences is B's Avg. Len. minus A's on the shared seeds, and its standard error is the
differences' standard deviation over sqrt(n), far smaller than two unpaired errors when the
layouts, not the policies, decide most of an episode.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

RESULTS_FILE = "results.json"


def load_results(path: str | Path) -> dict[str, Any]:
    """A palm-eval results.json, given it or the folder that holds it."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULTS_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{path}: expected a palm-eval output folder or its {RESULTS_FILE}")
    return json.loads(p.read_text())


def load_pooled(paths: str) -> dict[str, Any]:
    """Several palm-eval runs (comma-separated folders or results.json) as one: each condition's
    episodes of all of them. A seed that two of them ran in the same condition is refused."""
    named = [p for p in paths.split(",") if p]
    if not named:
        raise ValueError(f"{paths!r}: expected one or more palm-eval output folders, joined by commas")
    pooled: dict[str, Any] = {"conditions": {}}
    for path in named:
        for cond, summary in load_results(path)["conditions"].items():
            episodes = pooled["conditions"].setdefault(cond, {"episodes_detail": []})["episodes_detail"]
            seen = {int(ep["seed"]) for ep in episodes}
            twice = sorted(seen & {int(ep["seed"]) for ep in summary["episodes_detail"]})
            if twice:
                raise ValueError(
                    f"{path}: seeds {twice[:5]} of condition {cond!r} are in an earlier run too: "
                    "expected runs over other seeds"
                )
            episodes.extend(summary["episodes_detail"])
    return pooled


def completed_by_seed(results: dict[str, Any], condition: str) -> dict[int, int]:
    """{seed: subtasks completed in a row} of one condition of a palm-eval results.json."""
    return {int(ep["seed"]): int(ep["completed"]) for ep in results["conditions"][condition]["episodes_detail"]}


def paired_difference(a: dict[int, int], b: dict[int, int]) -> dict[str, float]:
    """B minus A over the seeds both ran: n, each mean, the mean difference and its standard error."""
    seeds = sorted(a.keys() & b.keys())
    if not seeds:
        raise ValueError("the two runs share no seed: a paired comparison needs the same seeds")
    diffs = [b[s] - a[s] for s in seeds]
    n = len(diffs)
    mean = sum(diffs) / n
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1)) if n > 1 else float("nan")
    return {
        "n": n,
        "a": sum(a[s] for s in seeds) / n,
        "b": sum(b[s] for s in seeds) / n,
        "diff": mean,
        "se": sd / math.sqrt(n),
        "b_better": sum(d > 0 for d in diffs),
        "a_better": sum(d < 0 for d in diffs),
    }


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, dict[str, float]]:
    """paired_difference for every condition both results have."""
    shared = [c for c in a["conditions"] if c in b["conditions"]]
    if not shared:
        raise ValueError(f"no condition in common: {sorted(a['conditions'])} against {sorted(b['conditions'])}")
    return {c: paired_difference(completed_by_seed(a, c), completed_by_seed(b, c)) for c in shared}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m palm.eval.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("a", help="palm-eval folder (or results.json): the baseline; A1,A2 pools runs on other seeds")
    ap.add_argument("b", help="palm-eval output folder (or results.json): the one compared with it; B1,B2 as for A")
    args = ap.parse_args(argv)
    try:
        rows = compare(load_pooled(args.a), load_pooled(args.b))
    except (OSError, ValueError, KeyError) as exc:
        ap.error(str(exc))
    print("| condition | seeds | A | B | B - A | SE | t | seeds B better / A better |")
    print("|---|---|---|---|---|---|---|---|")
    for cond, r in rows.items():
        t = r["diff"] / r["se"] if r["se"] > 0 else float("nan")
        print(
            f"| {cond} | {r['n']} | {r['a']:.2f} | {r['b']:.2f} | {r['diff']:+.2f} | {r['se']:.2f} | {t:+.1f} | "
            f"{r['b_better']} / {r['a_better']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
