"""python -m palm.eval.count_replay RUN [RUN ...]: palm-serve's subtask count replayed under other rules.

A model trained on the whole-task instruction (Metadata `instruction_mode` "task") is never switched:
its actions do not depend on the subtask count, so the count under any other switch rule follows
from one evaluation's log. Each RUN is a palm-eval output folder: its server.log has every Act's
progress (`event=act ... progress=P`, three decimals) and every Reset's seed (server.log.gz in
docs/results), its results.json
each episode's subtasks completed in a row. For each rule (phi x confirming Acts x dwell, the last
subtask confirmed on --done-confirm-acts) the replay runs palm-serve's own `SubtaskTracker` over
each episode's Acts and prints how often the final count equals the subtasks completed, runs ahead
or lags, and in how many episodes it reached the end (`episode_done`) with fewer completed: the
episodes an evaluation under that rule would have stopped early. An episode the evaluation's own
rule ended early has no Acts after that point, so its replay under a later rule is cut there too.

    python -m palm.eval.count_replay docs/results/... runs/eval-x --threshold 0.7 0.8 0.9 --confirm 1 2
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from palm.eval.rollout import policy_seed
from palm_client.usage import ArgumentParser, UsageError, run_cli
from palm_server.episodes import SubtaskTracker

PROG = "python -m palm.eval.count_replay"
RESET = re.compile(r"event=reset episode=(\S+) .*? seed=(\d+) subtasks=(\d+)")
ACT = re.compile(r"event=act episode=(\S+) seq=\d+ .*? subtask=(\d+)/\d+ progress=([0-9.]+|nan)")


def server_log(run: Path) -> str:
    """The folder's server.log, or its gzipped copy (how docs/results keeps it)."""
    plain, packed = run / "server.log", run / "server.log.gz"
    if plain.is_file():
        return plain.read_text()
    if packed.is_file():
        return gzip.decompress(packed.read_bytes()).decode()
    raise UsageError("runs", f"{str(run)[:200]} has no server.log or server.log.gz (expected a palm-eval --out folder)")


def read_run(run: Path) -> list[dict]:
    """One palm-eval folder -> per episode {seed, completed, count, progress (Acts,), logged (Acts,)}."""
    summary = json.loads((run / "results.json").read_text())
    episodes = next(iter(summary["conditions"].values()))["episodes_detail"]
    by_policy_seed = {policy_seed(int(e["seed"]), int(summary.get("noise_seed") or 0)): e for e in episodes}
    opened, progress, logged = {}, defaultdict(list), defaultdict(list)
    for line in server_log(run).splitlines():
        if m := RESET.search(line):
            opened[m.group(1)] = (int(m.group(2)), int(m.group(3)))
        elif m := ACT.search(line):
            logged[m.group(1)].append(int(m.group(2)))
            progress[m.group(1)].append(float(m.group(3)))
    out = []
    for episode_id, (seed, count) in opened.items():
        if seed in by_policy_seed:  # one Reset per episode (the server's own switch: not --switch simulator)
            e = by_policy_seed[seed]
            out.append(
                {
                    "seed": int(e["seed"]),
                    "completed": int(e["completed"]),
                    "count": count,
                    "progress": np.asarray(progress[episode_id], np.float32),
                    "logged": logged[episode_id],
                }
            )
    return out


def replay(
    progress: np.ndarray, count: int, threshold: float, confirm: int, dwell: int, done_confirm: int
) -> list[int]:
    """The count after each Act under one rule (palm-serve's SubtaskTracker, fed the logged progress)."""
    tracker = SubtaskTracker(count, threshold, dwell, [], confirm_acts=confirm, done_confirm_acts=done_confirm)
    after = []
    for p in progress:
        tracker.update(np.array([p]))
        after.append(tracker.index)
    return after


def final_count(episode: dict, threshold: float, confirm: int, dwell: int, done_confirm: int) -> int:
    after = replay(episode["progress"], episode["count"], threshold, confirm, dwell, done_confirm)
    return after[-1] if after else 0


def summarize(episodes: list[dict], threshold: float, confirm: int, dwell: int, done_confirm: int) -> dict:
    final = np.array([final_count(e, threshold, confirm, dwell, done_confirm) for e in episodes])
    completed = np.array([e["completed"] for e in episodes])
    counts = np.array([e["count"] for e in episodes])
    error = final - completed
    return {
        "threshold": threshold,
        "confirm": confirm,
        "dwell": dwell,
        "episodes": len(episodes),
        "exact": float(np.mean(error == 0)),
        "ahead": float(np.mean(error > 0)),
        "behind": float(np.mean(error < 0)),
        "mean_error": float(error.mean()),
        "early_done": int(np.sum((final == counts) & (completed < counts))),
    }


def build_parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="palm-eval output folders (server.log and results.json)")
    ap.add_argument(
        "--threshold", type=float, nargs="+", default=[0.7, 0.8, 0.9], help="phi values (default 0.7 0.8 0.9)"
    )
    ap.add_argument("--confirm", type=int, nargs="+", default=[1, 2], help="confirming Acts (default 1 2)")
    ap.add_argument("--dwell", type=int, nargs="+", default=[3], help="minimum Acts in a subtask (default 3)")
    ap.add_argument("--done-confirm-acts", type=int, default=2, help="the last subtask's confirming Acts (default 2)")
    return ap


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    episodes = []
    for run in args.runs:
        folder = Path(run)
        if not (folder / "results.json").is_file():
            raise UsageError("runs", f"{str(folder)[:200]} has no results.json (expected a palm-eval --out folder)")
        episodes += read_run(folder)
    if not episodes:
        raise UsageError("runs", "no episode's Reset found in the server logs")
    print(f"{len(episodes)} episodes; the last subtask confirmed on {args.done_confirm_acts} Acts")
    print("| phi | confirm | dwell | count = completed | ahead | behind | mean count - completed | ended early |")
    print("|---|---|---|---|---|---|---|---|")
    for threshold in args.threshold:
        for confirm in args.confirm:
            for dwell in args.dwell:
                r = summarize(episodes, threshold, confirm, dwell, args.done_confirm_acts)
                rates = f"{r['exact']:.0%} | {r['ahead']:.0%} | {r['behind']:.0%}"
                print(f"| {threshold:g} | {confirm} | {dwell} | {rates} | {r['mean_error']:+.2f} | {r['early_done']} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_cli(PROG, _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
