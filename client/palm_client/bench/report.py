"""palm-bench's outputs: the latency targets, the rich tables and the plot."""

from __future__ import annotations

import math
import sys

from rich.console import Console
from rich.table import Table

from palm_client.bench.runs import variant_name

_err = Console(stderr=True)


def progress(what: str) -> None:
    _err.print(f"[dim]palm-bench: {what} ...[/dim]")


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _find(result: dict, mode: str, concurrency: int) -> dict | None:
    return next((r for r in result["runs"] if r["mode"] == mode and r["concurrency"] == concurrency), None)


def _target(name: str, target: str, measured: float | None, ok: bool | None, unit: str = "", note: str = "") -> dict:
    return {"name": name, "target": target, "measured": measured, "unit": unit, "met": ok, "note": note}


def targets(result: dict) -> list[dict]:
    """The latency targets (README "Performance") this run measured, each with its figure and whether it is met."""
    meta, out = result["meta"], []
    cams = meta.get("cameras", {})
    payload = f"{len(cams)} x {next(iter(cams.values()), 0)}px {meta['encoding']}"
    if cams and set(cams.values()) != {224} or meta["encoding"].lower() != "raw":
        payload += " (the target is for 2 x 224px raw: run --preset paper)"
    over = {m: (_find(result, m, 1) or {}).get("overhead_ms", {}).get("p50") for m in ("zmq", "grpc", "openpi")}
    for mode, limit in (("zmq", 0.4), ("grpc", 1.5)):
        if over[mode] is not None:
            out.append(_target(f"{mode} transport overhead p50, 1 episode", f"<= {limit} ms", over[mode],
                               over[mode] <= limit, "ms", payload))
    for secure, plain in (("grpc-tls", "grpc"), ("zmq-curve", "zmq")):
        s = (_find(result, secure, 1) or {}).get("overhead_ms", {}).get("p50")
        if s is not None and over[plain] is not None:
            extra = s - over[plain]
            out.append(_target(f"cost of tokens + {secure.split('-')[1].upper()} per Act p50 ({secure} - {plain} "
                               "overhead), 1 episode", "<= 0.3 ms", extra, extra <= 0.3, "ms", payload))
    if over["zmq"] is not None and over["openpi"] is not None:
        ratio = over["zmq"] / over["openpi"] if over["openpi"] > 0 else math.inf
        out.append(_target("zmq overhead / openpi overhead, 1 episode", "<= 0.5", ratio, ratio <= 0.5, "x",
                           f"zmq {over['zmq']:.3f} ms vs openpi {over['openpi']:.3f} ms"))
    echo = result.get("echo", {})
    for mode, floor in (("zmq", "zmq+think"), ("zmq-spin", "zmq+think"), ("grpc", "grpc+think")):
        mine, base = (_find(result, mode, 1) or {}).get("overhead_ms", {}).get("p50"), echo.get(floor, {}).get("p50")
        if mine is not None and base:
            out.append(_target(f"{mode} overhead / the {floor} echo floor, 1 episode", "<= 1.2x", mine / base,
                               mine / base <= 1.2, "x", f"{mine:.3f} ms vs {base:.3f} ms"))
    if meta["preset"] == "paper" and meta["device"] == "cpu" and not meta.get("ckpt"):
        served = variant_name(meta["dtype"], meta.get("encoder_runtime", "torch"), meta.get("compile", meta.get("compile_sampling", False)))
        for run in result["runs"]:
            if run["mode"].startswith("inproc") and run["concurrency"] == 1 and "uncached" not in run["mode"]:
                name = served if run["mode"] == "inproc" else run["mode"].removeprefix("inproc-")
                p50 = run["latency_ms"]["p50"]
                out.append(_target(f"paper cached {name} step p50 (inproc)", "<= 150 ms", p50, p50 <= 150, "ms",
                                   f"{meta['threads']} threads, {meta['device']}"))
        bf16 = _find(result, "inproc" if meta["dtype"] == "bf16" else "inproc-bf16", 1)
        base = _find(result, "inproc-fp32-uncached", 1)
        if bf16 and base:
            p50 = bf16["latency_ms"]["p50"]
            speed = base["latency_ms"]["p50"] / p50
            out.append(_target("paper cached bf16 vs uncached fp32", ">= 4x", speed, speed >= 4, "x",
                               f"{base['latency_ms']['p50']:.0f} ms -> {p50:.0f} ms"))
    if meta["device"].startswith("cuda") and meta["preset"] == "paper":
        step = _find(result, "inproc", 1)
        if step:
            p50 = step["latency_ms"]["p50"]
            out.append(_target(f"paper {meta['dtype']} step p50 on GPU (inproc)", "<= 25 ms", p50, p50 <= 25, "ms",
                               meta.get("gpu", meta["device"])))
        for mode in ("zmq", "grpc"):
            r = _find(result, mode, 1)
            if r:
                p50 = r["latency_ms"]["p50"]
                out.append(_target(f"paper full Act round trip p50 on GPU ({mode})", "<= 30 ms (paper: ~70 ms)", p50,
                                   p50 <= 30, "ms", meta.get("gpu", meta["device"])))
    if meta["preset"] == "tiny":
        for mode in ("zmq", "grpc", "openpi", "inproc"):
            one, eight = _find(result, mode, 1), _find(result, mode, 8)
            if one and eight:
                gain = eight["throughput_acts_s"] / one["throughput_acts_s"]
                out.append(_target(f"tiny {mode}: Acts/s at 8 episodes / at 1", ">= 3x", gain, gain >= 3, "x",
                                   f"{one['throughput_acts_s']:.0f} -> {eight['throughput_acts_s']:.0f} Acts/s, "
                                   f"batch {eight['batch_size_mean']:.1f}"))
                lat = eight["latency_ms"]
                tail = lat["p99"] / lat["p50"]
                out.append(_target(f"tiny {mode}: p99 / p50 at 8 episodes", "<= 2x", tail, tail <= 2, "x",
                                   f"p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms"))
    return out + scale_targets(result)


def scale_targets(result: dict) -> list[dict]:
    """Past one machine: what Envoy and the pool add per Act, against gRPC straight to a replica at one
    episode, as transport overhead (client latency minus the server's total: the model's own time,
    noisy on a shared machine, cancels out); and the throughput of all replicas (pool) against one
    (grpc) at the highest concurrency."""
    out, direct = [], _find(result, "grpc", 1)
    for mode, p50_max, p99_max in (("front", 1.0, 2.0), ("pool", 0.1, None)):
        run = _find(result, mode, 1)
        if not (run and direct):
            continue
        for q, limit in (("p50", p50_max), ("p99", p99_max)):
            if limit is None:
                continue
            mine, base = run["overhead_ms"][q], direct["overhead_ms"][q]
            out.append(_target(f"{mode} adds {q} (overhead), 1 episode", f"<= {limit} ms", mine - base,
                               mine - base <= limit, "ms", f"overhead {base:.3f} -> {mine:.3f} ms"))
    top = max((r["concurrency"] for r in result["runs"]), default=0)
    one, many = _find(result, "grpc", top), _find(result, "pool", top)
    if one and many and result["meta"].get("replicas", 1) > 1:
        gain = many["throughput_acts_s"] / one["throughput_acts_s"]
        out.append(_target(f"{result['meta']['replicas']} replicas / 1: Acts/s at {top} episodes", ">= 1.7x", gain,
                           gain >= 1.7, "x", f"{one['throughput_acts_s']:.0f} -> {many['throughput_acts_s']:.0f} "
                           f"Acts/s on {result['meta']['cores']} cores (the target needs a core per replica)"))
    return out


def _f(x, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


def print_tables(result: dict) -> None:
    console = Console(file=sys.stdout, width=200)
    m = result["meta"]
    console.print(f"[bold]palm-bench[/bold] {m['command']}")
    console.print(f"{m['time_utc']}  {m['cpu']} ({m['cores']} cores)  device {m['device']}  torch threads {m['threads']}  "
                  f"load avg {m['load_avg_start'][0]:.2f} -> {m.get('load_avg_end', [float('nan')])[0]:.2f}")
    if "matmul_gflops" in result:
        mm = result["matmul_gflops"]
        console.print(f"matmul throughput: fp32 {mm['fp32']:.0f} GFLOP/s, bf16 {mm['bf16']:.0f} GFLOP/s; "
                      f"one step = {result['model']['flops_per_act'] / 1e9:.2f} GFLOP")
    t = Table(title=f"Acts ({m['preset'] if not m.get('ckpt') else m['ckpt']}, {m['dtype']}, {m['encoding']}, "
                    f"{m['steps']} steps + {m['warmup']} warmup per episode)")
    cols = ["mode", "eps", "p50", "p90", "p99", "max", "Acts/s", "queue", "decode", "encode", "backbone", "sampling",
            "total", "batch", "ovh p50", "ovh p99", "req B", "resp B", "GFLOP/s", "%mm", "wMB/step"]
    for c in cols:
        t.add_column(c, justify="left" if c == "mode" else "right")
    for r in result["runs"]:
        s = r["server_ms"]
        t.add_row(r["mode"], str(r["concurrency"]), *(_f(r["latency_ms"][k]) for k in ("p50", "p90", "p99", "max")),
                  _f(r["throughput_acts_s"]),
                  *(_f(s.get(k, {}).get("p50"), 2 if k in ("queue", "decode") else 1)
                    for k in ("queue", "decode", "encode", "backbone", "sampling", "total")),
                  _f(r["batch_size_mean"]), _f(r["overhead_ms"]["p50"], 3), _f(r["overhead_ms"]["p99"], 3),
                  str(r["bytes"]["request"] or "-"), str(r["bytes"]["response"] or "-"),
                  _f(r.get("model_gflops_per_s")), _f(100 * r["matmul_fraction"], 0) + "%" if "matmul_fraction" in r else "-",
                  _f(r["weight_bytes_per_act"] / 1e6) if r.get("weight_bytes_per_act") else "-")
    console.print(t)
    if result.get("echo"):
        e = Table(title="loopback echo floors (same request bytes, no server logic)")
        for c in ("transport", "p50", "p90", "p99", "max", "bytes", "think ms"):
            e.add_column(c, justify="left" if c == "transport" else "right")
        for name, v in result["echo"].items():
            e.add_row(name, *(_f(v[k], 3) for k in ("p50", "p90", "p99", "max")), str(v["bytes"]),
                      _f(v.get("think_ms")))
        console.print(e)
    if result.get("targets"):
        tt = Table(title="targets")
        for c in ("target", "want", "measured", "met", "note"):
            tt.add_column(c)
        for g in result["targets"]:
            met = "[green]met[/green]" if g["met"] else "[red]not met[/red]"
            tt.add_row(g["name"], g["target"], f"{_f(g['measured'], 3)} {g['unit']}", met, g["note"])
        console.print(tt)
    for note in result.get("notes", []):
        console.print(f"[yellow]note:[/yellow] {note}")


def plot(result: dict, path: str) -> None:
    """Latency CDF and transport-overhead CDF per mode (lowest concurrency); Acts/s and p99 vs concurrency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax1, ax0, ax2) = plt.subplots(1, 3, figsize=(18, 5))
    levels = sorted({r["concurrency"] for r in result["runs"]})
    for r in result["runs"]:
        if r["concurrency"] == levels[0] and r["samples_ms"]:
            x = np.sort(r["samples_ms"])
            ax1.plot(x, np.arange(1, x.size + 1) / x.size, label=r["mode"])
        if r["concurrency"] == levels[0] and r.get("overhead_samples_ms") and r["mode"] != "inproc" \
                and not r["mode"].startswith("inproc-"):
            x = np.sort(r["overhead_samples_ms"])
            ax0.plot(x, np.arange(1, x.size + 1) / x.size, label=r["mode"])
    for name, e in result.get("echo", {}).items():
        ax0.axvline(e["p50"], ls=":", lw=1, color="gray")
        ax0.text(e["p50"], 0.02, f" {name} echo p50", rotation=90, fontsize=7, color="gray", va="bottom")
    ax0.set_xscale("log")
    ax0.set_xlabel("transport overhead per Act: client latency - server total (ms, log)")
    ax0.set_title("transport overhead CDF (dotted: echo floors)")
    ax0.grid(alpha=0.3)
    ax0.legend()
    ax1.set_xscale("log")
    ax1.set_xlabel("latency per Act (ms, log)")
    ax1.set_ylabel("fraction of Acts")
    ax1.set_title(f"latency CDF, {levels[0] if levels else '-'} episode(s)")
    ax1.grid(alpha=0.3)
    ax1.legend()
    ax3 = ax2.twinx()
    for mode in dict.fromkeys(r["mode"] for r in result["runs"]):
        rows = sorted((r for r in result["runs"] if r["mode"] == mode), key=lambda r: r["concurrency"])
        n = [r["concurrency"] for r in rows]
        (line,) = ax2.plot(n, [r["throughput_acts_s"] for r in rows], "o-", label=f"{mode} Acts/s")
        ax3.plot(n, [r["latency_ms"]["p99"] for r in rows], "x--", color=line.get_color(), alpha=0.6)
    ax2.set_xlabel("concurrent episodes")
    ax2.set_ylabel("Acts/s (solid)")
    ax3.set_ylabel("p99 latency ms (dashed)")
    ax2.set_title("concurrency sweep")
    ax2.grid(alpha=0.3)
    ax2.legend(loc="upper left", fontsize=8)
    m = result["meta"]
    fig.suptitle(f"{m['command']}  ({m['cpu']}, {m['threads']} threads, load {m['load_avg_start'][0]:.1f})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(results: dict[str, dict]) -> str:
    """README tables of palm-bench JSON results (run label -> result): the runs with their commands,
    every mode and concurrency, the echo floors and the targets, each row naming its run."""
    lines = []
    for label, res in results.items():
        m = res["meta"]
        mm = res.get("matmul_gflops", {})
        lines.append(f"- **{label}** `{m['command'].split(' --json')[0]}` — CPU {m['cpu']} ({m['cores']} cores), "
                     f"torch threads {m['threads']}, {m['time_utc']}, load average {m['load_avg_start'][0]:.1f} -> "
                     f"{m.get('load_avg_end', [math.nan])[0]:.1f}; matmul probe fp32 {_f(mm.get('fp32'), 0)} / bf16 "
                     f"{_f(mm.get('bf16'), 0)} GFLOP/s; one step {res.get('model', {}).get('flops_per_act', math.nan) / 1e9:.2f} GFLOP")
    lines += ["", "| run | preset dtype | mode | episodes | p50 ms | p99 ms | Acts/s | encode / backbone / sampling ms "
              "| server total ms | batch | overhead p50 ms | request | GFLOP/s (% matmul) | wMB/step |",
              "|---|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---:|"]
    for label, res in results.items():
        m = res["meta"]
        for r in res["runs"]:
            s = r["server_ms"]
            stages = " / ".join(_f(s.get(k, {}).get("p50"), 0) for k in ("encode", "backbone", "sampling"))
            inproc = r["mode"].startswith("inproc")
            share = f" ({100 * r['matmul_fraction']:.0f}%)" if "matmul_fraction" in r else ""
            wmb = _f(r["weight_bytes_per_act"] / 1e6, 0) if r.get("weight_bytes_per_act") else "-"
            request = "-" if inproc else f"{r['bytes']['request'] / 1e3:.0f} kB"
            lines.append(f"| {label} | {m['preset']} {m['dtype']} | {r['mode']} | {r['concurrency']} | "
                         f"{_f(r['latency_ms']['p50'])} | {_f(r['latency_ms']['p99'])} | {_f(r['throughput_acts_s'])} | "
                         f"{stages} | {_f(s.get('total', {}).get('p50'))} | {_f(r['batch_size_mean'])} | "
                         f"{'-' if inproc else _f(r['overhead_ms']['p50'], 2)} | "
                         f"{request} | "
                         f"{_f(r.get('model_gflops_per_s'), 0)}{share} | {wmb} |")
    echoes = {label: res["echo"] for label, res in results.items() if res.get("echo")}
    if echoes:
        names = list(dict.fromkeys(n for e in echoes.values() for n in e))
        lines += ["", "| run | " + " | ".join(f"{n} p50 ms" for n in names) + " |", "|---|" + "---:|" * len(names)]
        for label, e in echoes.items():
            lines.append(f"| {label} | " + " | ".join(_f(e.get(n, {}).get("p50"), 2) for n in names) + " |")
    lines += ["", "| target | want | measured | | run: note |", "|---|---|---|---|---|"]
    for label, res in results.items():
        for t in res.get("targets", []):
            met = "met" if t["met"] else "**not met**"
            lines.append(f"| {t['name']} | {t['target']} | {_f(t['measured'], 2)} {t['unit']} | {met} | "
                         f"{label}: {t['note']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """python -m palm_client.bench.report LABEL=RUN.json ...: the README tables of those palm-bench runs."""
    import json

    args = sys.argv[1:] if argv is None else argv
    if not args or any("=" not in a for a in args):
        print("usage: python -m palm_client.bench.report LABEL=RUN.json [LABEL=RUN.json ...]", file=sys.stderr)
        return 2
    results = {}
    for arg in args:
        label, path = arg.split("=", 1)
        with open(path) as f:
            results[label] = json.load(f)
    sys.stdout.write(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
