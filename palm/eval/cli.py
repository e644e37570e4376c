"""palm-eval: closed-loop evaluation of a PALM policy server on the fruit-table simulator.

Runs N seeded episodes (episode i uses seed SEED+i: scene layout, perturbation steps, policy
noise) through a running server (--server URL), a server it starts itself (--ckpt DIR, or
--random-init PRESET), or the scripted expert (--policy expert, a check of the harness). Each
episode ends when the simulator's detectors report every subtask done, after --max-steps, or when
the server declares the episode done (the policy's own decision to stop; --no-stop-on-done runs on).

Reports, in --out DIR (results.json, results.md, PNGs):
  - the paper's table: the share of episodes with at least k subtasks completed in a row,
    k = 1..6, and Avg. Len. (the mean completed in a row);
  - failure-mode rates, Repeat / Skip / Premature Stop: the fraction of episodes with at least
    one event (detection rules in palm/eval/metrics.py);
  - each --perturb condition beside the unperturbed one (the perturbation strikes twice per
    episode at seeded random steps in [10, 120));
  - predicted against true progress per episode (true progress: the training labels' keyframe
    anchors, recomputed from the roll-out), with its MAE and Pearson r.

--no-progress evaluates the ablation "PALM (no progress)": a model trained without progress
targets and without threshold switching. Reset carries the whole instruction and no subtask
list, so the instruction never switches and the server's progress tracker (and its episode_done)
is ignored; the episode runs until the simulator says done or the step budget ends.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

from palm.eval.report import markdown, write_report
from palm.eval.rollout import PERTURBATIONS, EvalOptions, run_episode

EPILOG = """\
examples:
  palm-eval --ckpt runs/fruit/ckpt --episodes 100 --out out/eval
  palm-eval --server grpc://127.0.0.1:50051 --episodes 20 --perturb relocate,lighting,distractors
  palm-eval --ckpt runs/fruit-noprog/ckpt --no-progress --episodes 100 --out out/eval-noprog
  palm-eval --random-init tiny --episodes 2 --max-steps 40      # smoke test of the whole loop
  palm-eval --policy expert --episodes 20                       # the harness on the expert
"""


def _perturbs(text: str) -> list[str]:
    out = []
    for k in (s.strip() for s in text.split(",")):
        k = "distractors" if k == "distractor" else k
        if k not in PERTURBATIONS:
            raise argparse.ArgumentTypeError(f"--perturb: expected a comma list of {', '.join(PERTURBATIONS)}, got {k!r}")
        out.append(k)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="palm-eval", description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("policy (one of)")
    src.add_argument("--server", metavar="URL", help="a running server: grpc://HOST:PORT or zmq://HOST:PORT")
    src.add_argument("--ckpt", metavar="DIR", help="start palm-serve --ckpt DIR on a free port, wait for SERVING, stop it at the end")
    src.add_argument("--random-init", metavar="PRESET", choices=["tiny", "paper"], help="start palm-serve --preset PRESET --random-init")
    src.add_argument("--policy", choices=["server", "expert"], default="server", help="'expert': the scripted expert, no server (default server)")
    src.add_argument("--serve-arg", action="append", default=[], metavar="ARG", help="extra argument for the started palm-serve (repeat), e.g. --serve-arg=--device=cuda")
    run = p.add_argument_group("episodes")
    run.add_argument("--episodes", type=int, default=10, help="episodes per condition (default 10)")
    run.add_argument("--workers", type=int, default=1,
                     help="simulator processes running episodes in parallel, each with its own connection; the server "
                          "micro-batches their Acts (default 1)")
    run.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed + i (default 0)")
    run.add_argument("--variant", default="paper", help="task variant: paper (six subtasks), random, chain1..chain3 (default paper)")
    run.add_argument("--max-steps", type=int, default=400, help="control steps per episode at 10 Hz (default 400)")
    run.add_argument("--perturb", type=_perturbs, action="append", default=[], metavar="KINDS",
                     help="also run each of these perturbations (comma list of relocate, lighting, distractors), each its own condition")
    run.add_argument("--no-progress", action="store_true", help="the no-progress ablation: whole instruction, no subtask switching (see above)")
    run.add_argument("--no-stop-on-done", action="store_true", help="keep running after the server declares the episode done")
    run.add_argument("--replan", choices=["chunk", "step"], default="chunk", help="play whole chunks (default) or re-ask every step")
    run.add_argument("--ensemble", action="store_true", help="temporal ensembling of overlapping chunks (with --replan step)")
    run.add_argument("--encoding", choices=["raw", "jpeg", "png"], default="raw", help="image encoding on the wire (default raw)")
    out = p.add_argument_group("output")
    out.add_argument("--out", default="out/eval", help="output directory (default out/eval)")
    out.add_argument("--plots", type=int, default=4, help="progress plots per condition (default 4)")
    out.add_argument("--quiet", action="store_true", help="no per-episode lines")
    return p


_WORKER: dict = {}


def _init_worker(job: dict) -> None:
    """One simulator (and one client connection) per worker process."""
    from palm.sim.env import FruitTableEnv

    client = None
    if job["url"]:
        from palm_client import PolicyClient

        client = PolicyClient.connect(job["url"], wait_s=60.0, encoding=job["encoding"])
    env = FruitTableEnv(image_size=job["size"], render_images=client is not None, variant=job["variant"], max_steps=job["max_steps"])
    _WORKER.update(env=env, client=client, opts=job["opts"])


def _run_task(task: tuple[str, int]):
    cond, seed = task
    return run_episode(_WORKER["env"], seed, cond, _WORKER["opts"], _WORKER["client"])


def _close_worker() -> None:
    if _WORKER.get("env") is not None:
        _WORKER["env"].close()
    if _WORKER.get("client") is not None:
        _WORKER["client"].close()
    _WORKER.clear()


def evaluate(args: argparse.Namespace) -> dict:
    """Run every condition; returns the summary written to args.out."""
    started = [x for x in (args.server, args.ckpt, args.random_init) if x]
    if args.policy == "expert" and started:
        raise SystemExit("palm-eval: --policy expert takes no --server/--ckpt/--random-init")
    if args.policy == "server" and len(started) != 1:
        raise SystemExit("palm-eval: give exactly one of --server URL, --ckpt DIR or --random-init PRESET (or --policy expert)")
    if args.episodes < 1 or args.workers < 1:
        raise SystemExit(f"palm-eval: --episodes and --workers expected >= 1, got {args.episodes} and {args.workers}")
    conditions = ["none"] + [k for group in args.perturb for k in group if k != "none"]
    conditions = list(dict.fromkeys(conditions))
    out = Path(args.out)
    opts = EvalOptions(max_steps=args.max_steps, variant=args.variant, progress=not args.no_progress,
                       stop_on_done=not (args.no_stop_on_done or args.no_progress), replan=args.replan,
                       ensemble=args.ensemble, encoding=args.encoding)
    server = client = None
    name, url = "scripted expert", None
    try:
        if args.policy == "server":
            from palm_client import PolicyClient

            url = args.server
            if not url:
                from palm.eval.server import ServerProcess

                serve = ["--ckpt", args.ckpt] if args.ckpt else ["--preset", args.random_init, "--random-init"]
                server = ServerProcess([*serve, *args.serve_arg], out / "server.log").start()
                url = server.url
            client = PolicyClient.connect(url, wait_s=60.0, encoding=args.encoding)
            m = client.metadata
            name = f"{m.get('model_name', 'PALM')} ({m.get('preset', '?')}, {str(m.get('checkpoint_hash', ''))[:12]})"
            size = int(client.cameras.get("base", (128, 128))[0])
        else:
            size = 128
        job = {"url": url if args.policy == "server" else None, "encoding": args.encoding, "size": size, "variant": args.variant,
               "max_steps": args.max_steps, "opts": opts}
        tasks = [(cond, args.seed + i) for cond in conditions for i in range(args.episodes)]
        logs: dict[str, list] = {cond: [] for cond in conditions}
        t0 = time.perf_counter()
        pool = mp.get_context("spawn").Pool(args.workers, _init_worker, (job,)) if args.workers > 1 else None
        if pool is None:
            _init_worker(job)
        finished = False
        try:
            results = pool.imap(_run_task, tasks) if pool is not None else map(_run_task, tasks)
            for lg in results:
                logs[lg.condition].append(lg)
                if not args.quiet:
                    print(f"[{lg.condition}] seed {lg.seed}: {lg.completed}/{len(lg.subtask_kinds)} in a row, "
                          f"{lg.num_steps} steps, {lg.num_steps / max(lg.wall_s, 1e-9):.1f} steps/s", flush=True)
            finished = True
        finally:
            if pool is not None:
                pool.close() if finished else pool.terminate()  # an error or Ctrl-C stops the workers now
                pool.join()
            else:
                _close_worker()
        meta = {"policy_name": name, "policy": args.policy, "server": args.server, "ckpt": args.ckpt, "random_init": args.random_init,
                "episodes": args.episodes, "seed": args.seed, "variant": args.variant, "max_steps": args.max_steps,
                "no_progress": args.no_progress, "stop_on_done": opts.stop_on_done, "replan": args.replan,
                "image_size": size, "workers": args.workers, "wall_s": round(time.perf_counter() - t0, 1), "command": sys.argv}
        summary = write_report(out, logs, meta, args.plots)
    finally:
        if client is not None:
            client.close()
        if server is not None:
            server.stop()
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    summary = evaluate(args)
    print(markdown(summary))
    print(f"wrote {Path(args.out) / 'results.json'}, results.md and {len(summary['files'])} PNGs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["build_parser", "evaluate", "main"]
