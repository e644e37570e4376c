"""palm-eval outputs: results.json, results.md (the paper's tables) and PNG plots."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from palm.data.format import json_default
from palm.eval.metrics import (
    GRASP_HOLD_STEPS,
    GRASP_NEAR_CM,
    SETTLED_STEPS,
    EpisodeLog,
    failure_modes,
    failure_rates,
    grasp_attempts,
    grasp_summary,
    progress_error,
    stage_agreement,
    true_progress,
)
from palm.sim.record import subtask_axis
from palm_client.chain import chain_table


def summarize(logs_by_condition: Mapping[str, Sequence[EpisodeLog]], meta: Mapping[str, Any]) -> dict[str, Any]:
    """Everything palm-eval reports, as one JSON-able dict."""
    out: dict[str, Any] = {**meta, "conditions": {}}
    for cond, logs in logs_by_condition.items():
        K = max(len(lg.subtask_kinds) for lg in logs)
        out["conditions"][cond] = {
            **chain_table([lg.completed for lg in logs], K),
            "failure_rates": failure_rates(logs),
            "progress": progress_error(logs),
            "stage": stage_agreement(logs),
            "grasps": grasp_summary(logs),
            "steps_per_s": float(sum(lg.num_steps for lg in logs) / max(sum(lg.wall_s for lg in logs), 1e-9)),
            "episodes_detail": [
                {
                    "seed": lg.seed,
                    "completed": lg.completed,
                    "subtasks": len(lg.subtask_kinds),
                    "steps": lg.num_steps,
                    "server_done_step": lg.server_done_step,
                    "perturbations": lg.events,
                    "failures": failure_modes(lg),
                    "grasps": grasp_attempts(lg),
                    "wall_s": round(lg.wall_s, 2),
                }
                for lg in logs
            ],
        }
    return out


def markdown(summary: Mapping[str, Any]) -> str:
    """The paper's two tables: tasks completed in a row + Avg. Len., and failure-mode rates."""
    conds = summary["conditions"]
    K = max(len(c["in_a_row"]) for c in conds.values())
    name = summary.get("policy_name", "policy")
    n, seed = summary.get("episodes"), summary.get("seed")
    seeds = f"seeds {seed}-{seed + n - 1}" if isinstance(n, int) and isinstance(seed, int) else f"seeds from {seed}"
    if summary.get("noise_seed"):
        seeds += f", noise draw {summary['noise_seed']}"
    lines = [f"## {name}: {n} episodes per condition, {seeds}", ""]
    lines += [
        "| Condition | " + " | ".join(str(k) for k in range(1, K + 1)) + " | Avg. Len. |",
        "|---|" + "---|" * K + "---|",
    ]
    for cond, c in conds.items():
        rates = [f"{100 * c['in_a_row'].get(k, c['in_a_row'].get(str(k), 0.0)):.1f}%" for k in range(1, K + 1)]
        lines.append(f"| {cond} | " + " | ".join(rates) + f" | {c['avg_len']:.2f} |")
    lines += [
        "",
        "| Condition | Avg. Len. | Repeat | Skip | Premature Stop | Switch Ahead | progress MAE |",
        "|---|---|---|---|---|---|---|",
    ]
    for cond, c in conds.items():
        f = c["failure_rates"]
        mae = c["progress"]["mae"]
        lines.append(
            f"| {cond} | {c['avg_len']:.2f} | {100 * f['repeat']:.0f}% | {100 * f['skip']:.0f}% | "
            f"{100 * f['premature_stop']:.0f}% | {100 * f['switch_ahead']:.0f}% | "
            f"{'-' if mae is None else f'{mae:.3f}'} |"
        )
    stage_lines = [_stage_line(cond, c["stage"]) for cond, c in conds.items() if (c.get("stage") or {}).get("steps")]
    if stage_lines:
        lines += ["", "The model's stage head against the simulator's current subtask, per control step:", ""]
        lines += stage_lines
    grasp_table = any(c.get("grasps", {}).get("closes") for c in conds.values())
    if grasp_table:
        lines += [
            "",
            "| Condition | gripper closes in picks | per episode | median distance to the fruit "
            f"| within {GRASP_NEAR_CM:g} cm | holding the fruit |",
            "|---|---|---|---|---|---|",
        ]
        for cond, c in conds.items():
            g = c.get("grasps") or {}
            if not g.get("closes"):
                lines.append(f"| {cond} | 0 | 0 | - | - | - |")
                continue
            lines.append(
                f"| {cond} | {g['closes']} | {g['per_episode']:.1f} | {g['median_cm']:.1f} cm | "
                f"{100 * g['near']:.0f}% | {100 * g['held']:.0f}% |"
            )
    lines += [
        "",
        "Episodes by subtasks completed in a row:",
        "",
        "| Condition | " + " | ".join(str(k) for k in range(K + 1)) + " |",
        "|---|" + "---|" * (K + 1),
    ]
    for cond, c in conds.items():
        counts = np.bincount([e["completed"] for e in c["episodes_detail"]], minlength=K + 1)
        lines.append(f"| {cond} | " + " | ".join(str(int(x)) for x in counts[: K + 1]) + " |")
    lines += _skipped_perturbations(conds)
    legend = (
        "Rates are the fraction of episodes with at least one event (rules in palm/eval/metrics.py); "
        "Switch Ahead (the server's subtask ahead of the simulator's for 10 steps) is a diagnostic, "
        "not one of the paper's modes."
    )
    if grasp_table:
        legend += (
            " The grasp table counts every close of the gripper during a pick subtask "
            f"(its tool-to-fruit distance in xy, and whether that fruit is held within {GRASP_HOLD_STEPS} steps)."
        )
    lines += ["", legend]
    if summary.get("command"):
        wall = f" ({summary['wall_s'] / 60:.0f} min)" if summary.get("wall_s") else ""
        command = [Path(summary["command"][0]).name, *summary["command"][1:]]  # palm-eval, not its install path
        lines += ["", f"Made by `{' '.join(command)}`{wall}."]
    return "\n".join(lines) + "\n"


def _stage_line(cond: str, st: Mapping[str, Any]) -> str:
    line = (
        f"- {cond}: agrees on {100 * st['agree']:.0f}% of {st['steps']} steps (behind {100 * st['behind']:.0f}%, "
        f"ahead {100 * st['ahead']:.0f}%); per subtask " + ", ".join(f"{100 * a:.0f}%" for a in st["by_subtask"])
    )
    if st.get("settled"):
        se = st["settled"]
        line += (
            f"; on the {se['steps']} steps at least {SETTLED_STEPS} from a switch {100 * se['agree']:.0f}% "
            f"(behind {100 * se['behind']:.0f}%, ahead {100 * se['ahead']:.0f}%)"
        )
    return line


def _skipped_perturbations(conds: Mapping[str, Any], shown: int = 8) -> list[str]:
    """A line per condition whose perturbation events could not all strike (palm.sim.perturb's
    PerturbationSkipped: no room on the table, no distractor left), with the first few seeds."""
    lines = []
    for cond, c in conds.items():
        events = [(e["seed"], p) for e in c["episodes_detail"] for p in e["perturbations"]]
        skipped = [f"seed {seed} at step {p['step']}" for seed, p in events if "skipped" in p]
        if skipped:
            more = f" and {len(skipped) - shown} more" if len(skipped) > shown else ""
            lines.append(
                f"- {cond}: {len(skipped)} of {len(events)} perturbation events skipped, nothing changed "
                f"(no room on the table or no distractor left): {', '.join(skipped[:shown])}{more}"
            )
    return ["", *lines] if lines else []


def plot_progress(log: EpisodeLog, path: str | Path) -> Path:
    """Predicted vs true progress over one episode, subtask indices below, perturbations dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(log.num_steps)
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(9, 4.8), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax.plot(t, true_progress(log), color="k", lw=1.5, label="true progress (keyframe anchors)")
    if np.isfinite(log.pred_progress).any():
        ax.plot(t, log.pred_progress, color="tab:orange", lw=1.2, label="predicted progress")
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("progress")
    ax.legend(loc="upper left", fontsize=8)
    bx.step(t, log.subtask + 1, where="post", color="k", label="simulator subtask")
    if (log.server_subtask >= 0).any():
        bx.step(t, log.server_subtask + 1, where="post", color="tab:orange", ls="--", label="server subtask")
    subtask_axis(bx, len(log.subtask_kinds))
    bx.set_xlabel("control step (10 Hz)")
    bx.legend(loc="upper left", fontsize=8)
    for e in log.events:
        if "skipped" in e:  # it changed nothing
            continue
        for a in (ax, bx):
            a.axvline(e["step"], color="tab:red", ls=":", lw=1)
    ax.set_title(
        f"seed {log.seed} [{log.condition}]: {log.completed}/{len(log.subtask_kinds)} subtasks in a row", fontsize=9
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_chain(summary: Mapping[str, Any], path: str | Path) -> Path:
    """Share of episodes completing >= k subtasks in a row, one line per condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for cond, c in summary["conditions"].items():
        ks = sorted(int(k) for k in c["in_a_row"])
        ax.plot(ks, [100 * c["in_a_row"][k] for k in ks], marker="o", label=f"{cond} (Avg. Len. {c['avg_len']:.2f})")
    ax.set_xlabel("subtasks completed in a row (>= k)")
    ax.set_ylabel("episodes (%)")
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(
    out: str | Path,
    logs_by_condition: Mapping[str, Sequence[EpisodeLog]],
    meta: Mapping[str, Any],
    plots_per_condition: int = 4,
) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(logs_by_condition, meta)
    files = [str(plot_chain(summary, out / "chain.png"))]
    for cond, logs in logs_by_condition.items():
        for lg in list(logs)[:plots_per_condition]:
            files.append(str(plot_progress(lg, out / f"progress_{cond}_seed{lg.seed}.png")))
    summary["files"] = files
    (out / "results.json").write_text(json.dumps(summary, indent=1, default=json_default))
    (out / "results.md").write_text(markdown(summary))
    return summary
