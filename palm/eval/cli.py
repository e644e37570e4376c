"""palm-eval: closed-loop evaluation of a PALM policy server on the fruit-table simulator.

Runs N seeded episodes (episode i uses seed SEED+i: scene layout, perturbation steps, policy
noise; --noise-seed N draws other policy noise on the same layouts) through a running server
(--server URL), a server it starts itself (--ckpt DIR, or --preset PRESET --random-init; it answers
one Act at a time, so a rerun repeats every episode), or the scripted expert (--policy expert, a
check of the harness). Each
episode ends when the simulator's detectors report every subtask done, after --max-steps, or when
the server declares the episode done (the policy's own decision to stop; --no-stop-on-done runs on).

Reports, in --out DIR (results.json, results.md, PNGs):
  - the paper's table: the share of episodes with at least k subtasks completed in a row,
    k = 1..6, and Avg. Len. (the mean completed in a row);
  - failure-mode rates, Repeat / Skip / Premature Stop: the fraction of episodes with at least
    one event (detection rules in palm/eval/metrics.py);
  - each --perturb condition beside the unperturbed one (--perturb relocate: the perturbation
    strikes twice per episode at seeded random steps in [10, 120), the paper's protocol);
  - predicted against true progress per episode (true progress: the training labels' keyframe
    anchors, recomputed from the roll-out), with its MAE and Pearson r.

--no-progress evaluates the ablation "PALM (no progress)": a model trained without progress
targets and without threshold switching. Reset carries the whole instruction and no subtask
list, so the instruction never switches and the server's progress tracker (and its episode_done)
is ignored; the episode runs until the simulator says done or the step budget ends.

--switch simulator is a diagnostic that separates the switch rule's cost from the policy's: the
simulator's detectors switch the instruction instead of the server's progress. Each subtask runs
as its own server episode whose only subtask is that one (the history window starts afresh at
each switch), so the server's own switch never moves the instruction; its progress is still
reported, and the server subtask in the logs is the simulator's plus the server's own count
(Switch Ahead then reads: the server would have switched before the simulator). Only the last
subtask's episode_done ends the episode.
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import nullcontext
from pathlib import Path

from palm.eval.report import markdown, write_report
from palm.eval.rollout import EpisodeOptions, add_execution_args, run_episode
from palm.eval.served_model import add_served_model_args, check_served_model, served_model_args
from palm.sim.perturb import SPEC_HELP, Perturbation, parse_perturbations
from palm_client.contract import IMAGE_SIZE
from palm_client.security import add_connection_args, connect_from_args, security_from_args
from palm_client.usage import ArgumentParser, UsageError, at_least, run_cli, sigterm_as_interrupt
from palm_client.workers import WorkerPool

PROG = "palm-eval"
EPILOG = """\
examples:
  palm-eval --ckpt runs/fruit/ckpt --episodes 100 --out out/eval
  palm-eval --server grpc://127.0.0.1:50051 --episodes 20 --perturb relocate --perturb lighting --perturb distractors
  palm-eval --ckpt runs/fruit-noprog/ckpt --no-progress --episodes 100 --out out/eval-noprog
  palm-eval --preset tiny --random-init --episodes 2 --max-steps 40    # smoke test of the whole loop
  palm-eval --policy expert --episodes 20                             # the harness on the expert
"""


def _perturb_arg(text: str) -> list[Perturbation]:
    try:
        return parse_perturbations(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG, description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    src = p.add_argument_group("policy (one of)")
    src.add_argument(
        "--server", metavar="URL", help="a running server: grpc://HOST:PORT or zmq://HOST:PORT, or H1:P1,H2:P2"
    )
    src.add_argument(
        "--timeout",
        type=at_least(0.0, float),
        default=60.0,
        help="seconds to wait for the server to answer its first call (default 60)",
    )
    add_connection_args(p)
    add_served_model_args(
        src,
        ckpt_help="start palm-serve --ckpt DIR on a free port, wait for SERVING, stop it at the end",
        random_init_help="start palm-serve --preset PRESET --random-init (random weights; as in palm-serve, the "
        "preset comes from --preset; the older form --random-init PRESET still works)",
    )
    src.add_argument(
        "--policy",
        choices=["server", "expert"],
        default="server",
        help="'expert': the scripted expert, no server (default server)",
    )
    src.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra argument for the started palm-serve (repeat), e.g. --serve-arg=--device=cuda",
    )
    run = p.add_argument_group("episodes")
    run.add_argument("--episodes", type=at_least(1), default=10, help="episodes per condition (default 10)")
    run.add_argument(
        "--workers",
        type=at_least(1),
        default=1,
        help="simulator processes running episodes in parallel, each with its own connection; the server "
        "micro-batches their Acts (default 1)",
    )
    run.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed + i (default 0)")
    run.add_argument(
        "--noise-seed",
        type=at_least(0),
        default=0,
        help="the policy's sampling-noise draw: 0 (default) seeds each episode's Reset with its episode seed, N > 0 "
        "with a mix of both, so the same layouts run with other noise (how much of a difference is the draw)",
    )
    run.add_argument(
        "--variant", default="paper", help="task variant: paper (six subtasks), random, chain1..chain3 (default paper)"
    )
    run.add_argument(
        "--max-steps", type=at_least(1), default=400, help="control steps per episode at 10 Hz (default 400)"
    )
    run.add_argument(
        "--perturb",
        type=_perturb_arg,
        action="append",
        default=[],
        metavar="KIND[@STEP]",
        help=f"also run this perturbation as its own condition beside the unperturbed one (repeatable, or a "
        f"comma list). {SPEC_HELP}",
    )
    run.add_argument(
        "--no-progress",
        action="store_true",
        help="the no-progress ablation: whole instruction, no subtask switching (see above)",
    )
    run.add_argument(
        "--no-stop-on-done", action="store_true", help="keep running after the server declares the episode done"
    )
    run.add_argument(
        "--switch",
        choices=("server", "simulator"),
        default="server",
        help="who switches the subtask instruction: the server's progress rule (default) or the simulator's "
        "detectors (a diagnostic, see above)",
    )
    add_execution_args(run)
    out = p.add_argument_group("output")
    out.add_argument("--out", default="out/eval", help="output directory (default out/eval)")
    out.add_argument("--plots", type=at_least(0), default=4, help="progress plots per condition (default 4)")
    out.add_argument("--quiet", action="store_true", help="no per-episode lines")
    return p


_WORKER: dict = {}


def _init_worker(job: dict) -> None:
    """One simulator (and one client connection) per worker process."""
    from palm.sim.env import FruitTableEnv

    client = None
    if job["url"]:
        from palm_client import PolicyClient

        client = PolicyClient.connect(
            job["url"], wait_s=job["timeout"], encoding=job["encoding"], security=job["security"]
        )
    env = FruitTableEnv(
        image_size=job["size"], render_images=client is not None, variant=job["variant"], max_steps=job["max_steps"]
    )
    _WORKER.update(env=env, client=client, opts=job["opts"])


def _run_task(task: tuple[str, list[Perturbation], int]):
    cond, perturbations, seed = task
    return run_episode(_WORKER["env"], seed, _WORKER["opts"], _WORKER["client"], perturbations, condition=cond)


def _close_worker() -> None:
    if _WORKER.get("env") is not None:
        _WORKER["env"].close()
    if _WORKER.get("client") is not None:
        _WORKER["client"].close()
    _WORKER.clear()


def _serve_args(args: argparse.Namespace) -> list[str]:
    """The palm-serve arguments of --ckpt or --random-init (and --serve-arg, which comes last and so wins).
    The server answers one Act per model step (`--max-batch 1`): a micro-batch rounds differently from a
    single Act, and in closed loop that parts the roll-outs, so with it a rerun repeats every episode
    whatever --workers (README "Evaluation")."""
    return [*served_model_args(args), "--max-batch", "1", *args.serve_arg]


def _check_args(args: argparse.Namespace) -> None:
    check_served_model(args)
    started = [x for x in (args.server, args.ckpt, args.random_init) if x]
    if args.policy == "expert" and started:
        raise UsageError("--policy", "expert takes no --server/--ckpt/--random-init")
    if args.policy == "server" and len(started) != 1:
        raise UsageError(
            None, "give exactly one of --server URL, --ckpt DIR or --preset PRESET --random-init (or --policy expert)"
        )
    if args.switch == "simulator" and (args.no_progress or args.policy == "expert"):
        raise UsageError("--switch", "simulator needs a progress model served (not --no-progress or --policy expert)")


def evaluate(args: argparse.Namespace) -> dict:
    """Run every condition; returns the summary written to args.out."""
    _check_args(args)
    specs = {p.label: [p] for group in args.perturb for p in group}
    conditions = {"none": [], **specs}
    out = Path(args.out)
    opts = EpisodeOptions(
        max_steps=args.max_steps,
        variant=args.variant,
        progress=not args.no_progress,
        stop_on_done=not (args.no_stop_on_done or args.no_progress),
        replan=args.replan,
        ensemble=args.ensemble,
        noise_seed=args.noise_seed,
        switch=args.switch,
    )
    server = client = None
    name, url, max_batch, instruction_mode = "scripted expert", None, None, None
    try:
        if args.policy == "server":
            url = args.server
            if not url:
                from palm_client.serve_process import ServeProcess

                print(
                    f"{PROG}: starting palm-serve {' '.join(_serve_args(args))} (log: {out / 'server.log'})",
                    file=sys.stderr,
                    flush=True,
                )
                server = ServeProcess(_serve_args(args), out / "server.log").start()
                url = server.url
            client = connect_from_args(args, url, args.timeout, prog=PROG, encoding=args.encoding)
            m = client.metadata
            name = f"{m.get('model_name', 'PALM')} ({m.get('preset', '?')}, {str(m.get('checkpoint_hash', ''))[:12]})"
            size = int(client.cameras.get("base", (IMAGE_SIZE, IMAGE_SIZE))[0])
            max_batch = m.get("max_batch")  # 1: reproducible roll-outs; above, batched Acts part them
            instruction_mode = m.get("instruction_mode")  # "task": the server counts the subtasks, never switches
            if args.workers > 1 and isinstance(max_batch, int) and max_batch > 1:
                print(
                    f"{PROG}: note: the server batches up to {max_batch} Acts, so these --workers {args.workers} "
                    "roll-outs will not repeat on a rerun (palm-serve --max-batch 1 makes them)",
                    file=sys.stderr,
                )
        else:
            size = IMAGE_SIZE
        job = {
            "url": url if args.policy == "server" else None,
            "encoding": args.encoding,
            "size": size,
            "variant": args.variant,
            "max_steps": args.max_steps,
            "opts": opts,
            "timeout": args.timeout,  # each worker connects on its own, with the same credentials
            "security": security_from_args(args) if args.policy == "server" else None,
        }
        tasks = [(cond, specs_, args.seed + i) for cond, specs_ in conditions.items() for i in range(args.episodes)]
        logs: dict[str, list] = {cond: [] for cond in conditions}
        t0 = time.perf_counter()
        pool = WorkerPool(args.workers, initializer=_init_worker, initargs=(job,)) if args.workers > 1 else None
        if pool is None:
            _init_worker(job)
        try:
            with pool or nullcontext():  # the pool's exit: an error or Ctrl-C ends its workers at once
                results = pool.map(_run_task, tasks) if pool is not None else map(_run_task, tasks)
                for lg in results:
                    logs[lg.condition].append(lg)
                    if not args.quiet:
                        print(
                            f"[{lg.condition}] seed {lg.seed}: {lg.completed}/{len(lg.subtask_kinds)} in a row, "
                            f"{lg.num_steps} steps, {lg.num_steps / max(lg.wall_s, 1e-9):.1f} steps/s",
                            flush=True,
                        )
        finally:
            if pool is None:
                _close_worker()
        meta = {
            "policy_name": name,
            "policy": args.policy,
            "server": args.server,
            "ckpt": args.ckpt,
            "random_init": args.preset if args.random_init else None,
            "episodes": args.episodes,
            "seed": args.seed,
            "noise_seed": args.noise_seed,
            "server_max_batch": max_batch,
            "variant": args.variant,
            "max_steps": args.max_steps,
            "no_progress": args.no_progress,
            "stop_on_done": opts.stop_on_done,
            "switch": args.switch,
            "instruction_mode": instruction_mode,
            "replan": args.replan,
            "image_size": size,
            "workers": args.workers,
            "wall_s": round(time.perf_counter() - t0, 1),
            "command": getattr(args, "command", None),  # set by the CLI; unknown when evaluate() is called directly
        }
        summary = write_report(out, logs, meta, args.plots)
    finally:
        if client is not None:
            client.close()
        if server is not None:
            server.close()
    return summary


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    args.command = [PROG, *(sys.argv[1:] if argv is None else argv)]  # what results.md says made it
    summary = evaluate(args)
    print(markdown(summary))
    print(f"wrote {Path(args.out) / 'results.json'}, results.md and {len(summary['files'])} PNGs")
    return 0


def main(argv: list[str] | None = None) -> int:
    with sigterm_as_interrupt():  # SIGTERM stops the palm-serve it started, as Ctrl-C does
        return run_cli(PROG, _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["build_parser", "evaluate", "main"]
