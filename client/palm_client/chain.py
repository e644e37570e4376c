"""The paper's long-horizon table: the share of episodes that completed at least k subtasks in a
row (k = 1..K) and Avg. Len., the mean number completed in a row.

One computation for palm-sim, palm-eval and the CALVIN adapter (torch-free, plain numpy).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def chain_table(completed: Sequence[int], num_subtasks: int | Sequence[int]) -> dict[str, Any]:
    """{"in_a_row": {k: share with >= k done}, "avg_len": mean done, "all_done": share with every
    subtask done, "episodes": n} for the subtasks completed in a row per episode.

    `num_subtasks`: the subtasks of every episode, or one count per episode (task variants of
    different lengths; k then runs up to the longest)."""
    done = np.asarray(completed, dtype=np.int64)
    if done.size == 0:
        raise ValueError("completed: expected at least one episode")
    counts = np.broadcast_to(np.asarray(num_subtasks, dtype=np.int64), done.shape)
    top = int(counts.max())
    if done.min() < 0 or np.any(done > counts):
        raise ValueError(f"completed: expected values in [0, {top}], got [{done.min()}, {done.max()}]")
    return {
        "in_a_row": {k: float(np.mean(done >= k)) for k in range(1, top + 1)},
        "avg_len": float(done.mean()),
        "all_done": float(np.mean(done == counts)),
        "episodes": int(done.size),
    }


def format_chain_table(table: dict[str, Any], name: str = "PALM", unit: str = "episodes") -> str:
    """The table as the paper prints it: one header row of k, one row of percentages and Avg. Len."""
    rates = table["in_a_row"]
    head = f"{'Method':<28}" + "".join(f"{k:>9}" for k in rates) + f"{'Avg. Len.':>11}"
    row = f"{name:<28}" + "".join(f"{100 * r:>8.1f}%" for r in rates.values()) + f"{table['avg_len']:>11.2f}"
    return f"Subtasks completed in a row ({table['episodes']} {unit})\n{head}\n{row}"
