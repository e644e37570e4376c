"""Paired comparison of two palm-eval runs on the same seeds: `python -m palm.eval.compare A B`.

Each argument is a palm-eval output folder or its results.json, or several of them joined by commas,
pooled into one: runs over other seeds (`A1,A2`, such as 0-99 and 100-199), or other draws of the
policy's noise on the same seeds (palm-eval --noise-seed), whose outcomes average per seed. For every
condition both runs have, the seeds both ran are paired: per seed, subtasks completed in B (its mean
over B's draws) minus in A. The mean of those differences is B's Avg. Len. minus A's on the shared
seeds, and its standard error is the differences' standard deviation over sqrt(n). On the fruit task
the layouts decide little of an episode (two draws of one checkpoint on the same 100 seeds correlate
-0.24 to +0.29 per seed, docs/fruit-tiny.md "How far two evaluations of one checkpoint lie apart"), so pairing
removes little of the spread and more draws are what narrow it. `--table` prints each side's pooled
k-in-a-row table and failure-mode rates.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from palm.eval.metrics import MODES
from palm_client.chain import chain_table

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
    episodes of all of them, each tagged with its run's `noise_seed` (0 for runs before the flag). An
    episode of the same seed and noise draw in two of them is refused."""
    named = [p for p in paths.split(",") if p]
    if not named:
        raise ValueError(f"{paths!r}: expected one or more palm-eval output folders, joined by commas")
    pooled: dict[str, Any] = {"conditions": {}}
    for path in named:
        results = load_results(path)
        noise = int(results.get("noise_seed") or 0)
        for cond, summary in results["conditions"].items():
            episodes = pooled["conditions"].setdefault(cond, {"episodes_detail": []})["episodes_detail"]
            seen = {(int(ep["seed"]), ep["noise_seed"]) for ep in episodes}
            twice = sorted(s for s, n in seen & {(int(ep["seed"]), noise) for ep in summary["episodes_detail"]})
            if twice:
                raise ValueError(
                    f"{path}: seeds {twice[:5]} of condition {cond!r} with noise draw {noise} are in an earlier run "
                    "too: expected runs over other seeds or other draws (palm-eval --noise-seed)"
                )
            episodes.extend({**ep, "noise_seed": noise} for ep in summary["episodes_detail"])
    return pooled


def completed_by_seed(results: dict[str, Any], condition: str) -> dict[int, float]:
    """{seed: subtasks completed in a row} of one condition of a palm-eval results.json; a seed run
    in several noise draws (a `load_pooled` of them) gets the mean over its draws."""
    runs: dict[int, list[int]] = {}
    for ep in results["conditions"][condition]["episodes_detail"]:
        runs.setdefault(int(ep["seed"]), []).append(int(ep["completed"]))
    return {seed: sum(done) / len(done) for seed, done in runs.items()}


def pooled_table(results: dict[str, Any], condition: str) -> dict[str, Any]:
    """One condition's episodes, every draw counted: the k-in-a-row table (`chain_table`), the share of
    episodes with each failure mode, and how many seeds and draws they are."""
    episodes = results["conditions"][condition]["episodes_detail"]
    table = chain_table([int(ep["completed"]) for ep in episodes], [int(ep["subtasks"]) for ep in episodes])
    return {
        **table,
        "failure_rates": {m: sum(bool(ep["failures"][m]) for ep in episodes) / len(episodes) for m in MODES},
        "seeds": len({int(ep["seed"]) for ep in episodes}),
        "draws": len({ep.get("noise_seed", 0) for ep in episodes}),
    }


def paired_difference(a: dict[int, float], b: dict[int, float]) -> dict[str, float]:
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


def _print_tables(sides: dict[str, dict[str, Any]], conditions: list[str]) -> None:
    tables = {(name, cond): pooled_table(results, cond) for name, results in sides.items() for cond in conditions}
    ks = range(1, max(len(t["in_a_row"]) for t in tables.values()) + 1)
    print()
    print(
        f"| run | condition | episodes (seeds x draws) | {' | '.join(map(str, ks))} | Avg. Len. | {' | '.join(MODES)} |"
    )
    print("|---|---|---|" + "---|" * (len(ks) + 1 + len(MODES)))
    for (name, cond), t in tables.items():
        shares = " | ".join(f"{100 * t['in_a_row'].get(k, 0.0):.1f}%" for k in ks)
        modes = " | ".join(f"{100 * t['failure_rates'][m]:.0f}%" for m in MODES)
        count = f"{t['episodes']} ({t['seeds']} x {t['draws']})"
        print(f"| {name} | {cond} | {count} | {shares} | {t['avg_len']:.2f} | {modes} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m palm.eval.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "a", help="palm-eval folder (or results.json): the baseline; A1,A2 pools runs on other seeds or other draws"
    )
    ap.add_argument("b", help="palm-eval output folder (or results.json): the one compared with it; B1,B2 as for A")
    ap.add_argument("--table", action="store_true", help="also each side's pooled k-in-a-row table and failure rates")
    args = ap.parse_args(argv)
    try:
        a, b = load_pooled(args.a), load_pooled(args.b)
        rows = compare(a, b)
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
    if args.table:
        _print_tables({"A": a, "B": b}, list(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
