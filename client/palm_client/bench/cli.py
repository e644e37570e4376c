"""palm-bench: where every millisecond of an Act goes, for every transport, in one run."""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import msgpack

from palm_client import PolicyClient, codec, wire
from palm_client.bench import report, runs
from palm_client.bench.echo import grpc_echo, zmq_echo
from palm_client.bench.openpi_peer import observation
from palm_client.bench.procs import start_echo, start_front, start_secure_server, start_server
from palm_client.contract import ENCODER_RUNTIMES, SERVING_DTYPES
from palm_client.cores import model_threads, usable_cores
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_client.security import add_connection_args, security_from_args
from palm_client.usage import ArgumentParser, UsageError, at_least, lower_choice, run_cli, sigterm_as_interrupt

MODES = ("inproc", "grpc", "zmq", "openpi", "pool", "front")
# opt-in: the same round trips against a second palm-serve with tokens + TLS (gRPC) / tokens + CURVE (ZeroMQ)
SECURE_MODES = {"grpc-tls": "grpc", "zmq-curve": "zmq"}
# opt-in: the zmq round trips again with a client that polls tightly near the expected answer (--spin-us)
SPIN_MODES = {"zmq-spin": "zmq"}

DESCRIPTION = """\
Measure PALM policy latency and throughput in every serving mode in ONE run, so the modes compare
as ratios on a noisy machine:

  inproc   the policy called directly (policy.step_batch), no transport, no server; run first, in its
           own process (python -m palm.bench_inproc: the torch side), all concurrencies in a row
  grpc     full round trips through palm-serve with palm_client.PolicyClient over gRPC
  zmq      the same over ZeroMQ (DEALER -> ROUTER, msgpack)
  openpi   the real openpi-client package (its own venv: scripts/setup_openpi_env.sh) against
           palm-serve's openpi-compatible websocket (--ws-port), the same observation
  pool     gRPC through the palm_client pool over every replica (--replicas N, or a --server
           list grpc://H1:P1,H2:P2): episodes placed by power of two choices, then pinned
  front    gRPC through one Envoy in front of every replica (palm-envoy; --front URL for yours)
  zmq-spin (opt-in) zmq again with a client that sleeps until --spin-us before the expected answer,
           then polls without sleeping (PolicyClient(spin_us=...)): what the client's wake-up costs
  grpc-tls, zmq-curve (opt-in) the same against a second palm-serve with tokens, TLS and CURVE

With --replicas N (N >= 2) palm-bench starts N palm-serve replicas and Envoy in front of them;
grpc and zmq then talk to the first replica directly, so "front" minus "grpc" at one episode is
what Envoy adds, "pool" minus "grpc" what the pool adds, and "pool" against "grpc" at the
highest concurrency is the throughput of N replicas against one.

Unless --server is given, palm-bench starts its own palm-serve (a subprocess, free loopback ports,
every transport on, log level warning) and stops it at the end. Each episode is a closed loop: it
sends the newest observation (one synthetic image per camera at the size the server advertises,
RAW or JPEG, and a float32 (7,) state), waits for the answer, sends the next. --warmup Acts per
episode are not timed; all episodes start their timed Acts together.

Figures (per mode and concurrency; all times in ms):
  p50 p90 p99 max   percentiles of the client's latency per Act: the wall time of Episode.act
                    (image encoding, serialization, the round trip, decoding the answer); for
                    openpi the wall time of WebsocketClientPolicy.infer
  Acts/s            timed Acts of all episodes / wall time from the barrier to the last answer
  queue decode encode backbone sampling total
                    the server's per-stage timings, p50 over Acts: queue = waiting for the model
                    worker (micro-batching), decode = request to numpy (images included), encode =
                    the newest frame through the frozen encoders, backbone = the 7-step window
                    through the GPT backbone, sampling = the DiT's denoising steps, total = from
                    the transport's receipt of the request to the answer being ready
  batch             mean micro-batch size the server ran these Acts in
  overhead p50/p99  transport overhead: client latency minus server total, per Act (what the wire,
                    serialization and the client library cost; 0 for inproc)
  req/resp bytes    bytes of one Act request and of its answer as serialized on that transport
  GFLOP/s  %mm      achieved model FLOP/s (FLOPs of one step, counted by torch's FLOP counter,
                    times Acts/s) and that as a share of the matmul throughput (a 1024^3 GEMM in
                    the served dtype; fp32's for int8) measured in this run with the same thread count
  wMB/step          inproc: MB of weights one model step reads (each call of a layer reads its
                    weights again: the DiT's blocks once per sampling step), the bandwidth beside
                    the FLOPs
  echo floors       a bare echo of the same request bytes over loopback, no server logic:
                    ZeroMQ DEALER/ROUTER, gRPC unary (bytes in, bytes out), and openpi's client
                    against a websocket echo (openpi's msgpack-numpy format); "+think": the same
                    echo busy for the served step's p50 before answering (the think time is
                    subtracted): after tens of ms idle, waking the threads up costs time a tight
                    loop never shows, so this is the fair floor for the overhead column;
                    "+think+hop": gRPC thinking on a worker thread, the handler waiting for it
                    (palm-serve's shape), served by the sync server and by grpc.aio ("grpc-aio")
  targets           the latency targets (README "Performance") with the measured figure, met or not

Threads: --threads sets the torch threads of the server (OMP_NUM_THREADS) and of inproc; on a
shared machine, more threads than free cores is much slower, not faster.
"""

EPILOG = """\
examples:
  palm-bench --preset tiny --steps 50 --concurrency 1,2,4,8
  palm-bench --preset paper --dtype bf16 --inproc-variants bf16,fp32-uncached --steps 20
  palm-bench --preset paper --modes inproc --inproc-variants fp32,fp32-onnx,int8,int8-dynamic-onnx --steps 10
  palm-bench --server grpc://10.0.0.5:50051 --server zmq://10.0.0.5:5555 --modes grpc,zmq
  palm-bench --replicas 2 --modes grpc,pool,front --concurrency 1,8 --steps 30
  palm-bench --server grpc://h1:50051 --server grpc://h1:50051,h2:50051 --front grpc://h0:8080 --modes grpc,pool,front
  palm-bench --preset tiny --steps 20 --json out/bench.json --plot out/bench.png
"""


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers like 1,2,4,8, got {text!r}")
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers like 1,2,4,8, got {text!r}")
    return values


def _modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES and m not in SECURE_MODES and m not in SPIN_MODES]
    if bad or not modes:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of "
                                         f"{','.join([*MODES, *SECURE_MODES, *SPIN_MODES])}, "
                                         f"got {text!r}")
    return modes


def _variants(text: str) -> list[str]:
    out = [v.strip() for v in text.split(",") if v.strip()]
    if not out:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of DTYPE[-uncached][-compiled][-onnx|-onnx-int8], got {text!r}")
    for v in out:
        try:
            runs.parse_variant(v)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return out


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="palm-bench", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    what = p.add_argument_group("model (served by the bench's own palm-serve, and used by inproc)")
    what.add_argument("--preset", choices=["tiny", "paper"], default="tiny", help="random weights of this preset (default: tiny)")
    what.add_argument("--ckpt", metavar="DIR", help="a checkpoint directory instead of random weights")
    what.add_argument("--dtype", choices=SERVING_DTYPES, default="fp32",
                      help="served precision (default: fp32); README \"Serving precision and the encoder runtime\"")
    what.add_argument("--encoder-runtime", choices=ENCODER_RUNTIMES, default="torch",
                      help="what runs the served frozen ViT: torch, onnx (ONNX Runtime, CPU) or onnx-int8 (the same with "
                           "int8 matmul weights; default: torch)")
    what.add_argument("--compile", action="store_true",
                      help="serve with the DiT's denoising step and the frame encoder compiled ahead of time "
                           "(palm-serve --compile; inproc: the served variant DTYPE-compiled)")
    what.add_argument("--device", default="cpu", help="torch device for the server and inproc (default: cpu)")
    what.add_argument("--threads", type=int, default=None,
                      help="torch threads for the server and inproc (default: what palm-serve takes: the usable "
                           "cores, less one for the I/O threads from 3 cores up)")
    what.add_argument("--inproc-variants", type=_variants, default=None, metavar="LIST",
                      help="inproc configurations to time, stepped in turn (interleaved), each DTYPE[-uncached]"
                           "[-compiled][-onnx|-onnx-int8], e.g. fp32,fp32-compiled,int8,fp32-onnx,int8-dynamic-onnx-int8 "
                           "(default: the served one); 'uncached' re-encodes all 7 frames every step (the baseline of "
                           "the cache), 'compiled' runs the DiT's step and the frame encoder compiled ahead of time (AOTInductor), 'onnx' runs "
                           "the frozen ViT in ONNX Runtime, 'onnx-int8' with int8 matmul weights")
    srv = p.add_argument_group("server")
    srv.add_argument("--server", action="append", default=[], metavar="URL",
                     help="a running server instead of our own: grpc://H:P, zmq://H:P, ws://H:P (repeatable), "
                          "a replica list grpc://H1:P1,H2:P2 (the pool mode); modes without a URL are skipped")
    srv.add_argument("--replicas", type=int, default=1, metavar="N",
                     help="our palm-serve replicas (default: 1); N >= 2 adds the pool and front modes")
    srv.add_argument("--front", metavar="URL", help="a running Envoy front (palm-envoy) for the front mode")
    add_connection_args(p)
    srv.add_argument("--max-batch", type=int, default=8, help="our palm-serve's --max-batch (default: 8)")
    srv.add_argument("--max-wait-ms", type=float, default=2.0, help="our palm-serve's --max-wait-ms (default: 2)")
    load = p.add_argument_group("load")
    load.add_argument("--modes", type=_modes, default=list(MODES), metavar="LIST",
                      help=f"modes to run (default: {','.join(MODES)})")
    load.add_argument("--encoding", type=lower_choice(("raw", "jpeg")), default="raw", metavar="{raw,jpeg}",
                      help="camera image encoding on the wire: raw or jpeg, any case (default: raw; openpi always "
                           "sends raw arrays)")
    load.add_argument("--concurrency", type=_int_list, default=[1], metavar="N[,N...]",
                      help="concurrent episodes; a list sweeps, e.g. 1,2,4,8 (default: 1)")
    load.add_argument("--spin-us", type=at_least(1), default=500, metavar="US",
                      help="zmq-spin: poll tightly from this long before the expected answer until this long after "
                           "it (default: 500)")
    load.add_argument("--steps", type=at_least(1), default=50, help="timed Acts per episode (default: 50)")
    load.add_argument("--warmup", type=at_least(0), default=5, help="untimed Acts per episode first (default: 5)")
    load.add_argument("--no-echo", dest="echo", action="store_false", help="skip the loopback echo floors")
    load.add_argument("--openpi-python", metavar="PATH",
                      help="python of the openpi venv (default: $OPENPI_VENV/bin/python or .venv-openpi/bin/python)")
    out = p.add_argument_group("output")
    out.add_argument("--json", metavar="FILE", help="write every figure (and the raw latencies) as JSON")
    out.add_argument("--plot", metavar="FILE.png", help="latency CDFs per mode and the concurrency sweep")
    return p


def find_openpi_python(explicit: str | None) -> str | None:
    """The openpi venv's python: --openpi-python, $OPENPI_VENV, or .venv-openpi in the working tree or repo."""
    if explicit:
        return explicit
    candidates = []
    if os.environ.get("OPENPI_VENV"):
        candidates.append(Path(os.environ["OPENPI_VENV"]) / "bin" / "python")
    candidates += [Path.cwd() / ".venv-openpi/bin/python", Path(__file__).resolve().parents[3] / ".venv-openpi/bin/python"]
    return next((str(c) for c in candidates if c.exists()), None)


def _run_inproc(args, threads: int, with_runs: bool) -> tuple[dict | None, str]:
    """The in-process benchmark on the torch side (`python -m palm.bench_inproc`, its own process:
    this client never imports torch or palm): matmul throughput, FLOPs of one step and, with
    `with_runs`, the inproc runs. (None, why) when palm or torch is not installed here."""
    import subprocess

    cmd = [sys.executable, "-m", "palm.bench_inproc", "--preset", args.preset, "--dtype", args.dtype,
           "--encoder-runtime", args.encoder_runtime, *(["--compile"] if args.compile else []),
           "--device", args.device, "--threads", str(threads), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--concurrency", ",".join(str(n) for n in args.concurrency)]
    cmd += ["--ckpt", args.ckpt] if args.ckpt else []
    cmd += ["--variants", ",".join(args.inproc_variants)] if args.inproc_variants else []
    cmd += [] if with_runs else ["--no-runs"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        missing = [m for m in ("palm", "torch") if f"No module named '{m}" in proc.stderr]
        if missing:
            return None, f"{missing[0]} is not installed here: no inproc, no FLOP figures"
        raise RuntimeError(f"the in-process benchmark failed (exit {proc.returncode}): {proc.stderr[-1500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1]), ""


def main(argv: list[str] | None = None) -> int:
    with sigterm_as_interrupt():  # SIGTERM stops the palm-serve and echo children it started, as Ctrl-C does
        return run_cli("palm-bench", bench, argv)


def bench(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.openpi_python and not Path(args.openpi_python).exists():
        raise UsageError("--openpi-python", f"expected the openpi venv's python, {args.openpi_python} does not exist "
                                            "(make it with scripts/setup_openpi_env.sh)")
    threads = args.threads or model_threads(usable_cores())  # what palm-serve would take by default
    notes: list[str] = []
    result: dict = {"meta": {
        "command": "palm-bench " + shlex.join(sys.argv[1:] if argv is None else argv),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": platform.node(),
        "cpu": report.cpu_name(), "cores": os.cpu_count(), "load_avg_start": list(os.getloadavg()),
        "threads": threads, "device": args.device, "preset": args.preset, "ckpt": args.ckpt, "dtype": args.dtype,
        "encoder_runtime": args.encoder_runtime, "compile": args.compile,
        "encoding": args.encoding, "steps": args.steps, "warmup": args.warmup, "concurrency": args.concurrency,
        "modes": args.modes, "max_batch": args.max_batch, "max_wait_ms": args.max_wait_ms},
        "runs": [], "echo": {}, "notes": notes}
    urls = {("pool" if "," in u else u.split("://")[0]): u for u in args.server}
    if args.front:
        urls["front"] = args.front
    bad = [u for u in urls if u not in ("grpc", "zmq", "ws", "pool", "front")]
    if bad:
        raise UsageError("--server", f"expected grpc://, zmq:// or ws:// URLs, got {args.server}")
    if args.replicas < 1:
        raise UsageError("--replicas", f"expected 1 or more, got {args.replicas}")
    openpi_py = find_openpi_python(args.openpi_python) if "openpi" in args.modes else None
    if "openpi" in args.modes and not openpi_py:  # known before any server starts: none starts for it alone
        notes.append("openpi: skipped, no openpi venv (run scripts/setup_openpi_env.sh or pass --openpi-python)")
    result["meta"]["openpi_python"] = openpi_py
    served_modes = set(args.modes) - ({"openpi"} if not openpi_py else set())
    children = []
    try:
        inproc, flops_by = None, {}
        if args.server and "inproc" not in args.modes:
            notes.append("--server without inproc: no local model, so no FLOP figures")
        else:
            report.progress("in-process: matmul throughput (1024^3 GEMM), FLOPs of one step"
                            + (", the inproc runs" if "inproc" in args.modes else ""))
            inproc, why = _run_inproc(args, threads, with_runs="inproc" in args.modes)
            if inproc is None:
                notes.append(why)
        if inproc is not None:
            result["matmul_gflops"] = inproc["matmul_gflops"]
            result["model"] = {k: inproc["model"][k] for k in ("flops_per_act", "weight_bytes_per_act", "spec")}
            served = {"flops_per_act": result["model"]["flops_per_act"],
                      "matmul_gflops": result["matmul_gflops"]["bf16" if args.dtype == "bf16" else "fp32"]}
            if args.device != "cpu":  # the matmul probe runs on the CPU: no share of it for a GPU
                served["matmul_gflops"] = None
                notes.append("matmul throughput is the CPU's: %mm is left out for --device " + args.device)
                if inproc["gpu"]:
                    result["meta"]["gpu"] = inproc["gpu"]
            flops_by = {"served": served}
            result["runs"] += inproc["runs"]  # every inproc run first, in its own process
        if not args.server and served_modes & {"grpc", "zmq", "openpi", "pool", "front", *SPIN_MODES}:
            report.progress(f"starting {args.replicas} palm-serve ({args.preset if not args.ckpt else args.ckpt}, "
                            f"{args.dtype}, {threads} threads)")
            urls.update(start_replicas(args, threads, result, children))
        secure_urls, secure = {}, None
        if not args.server and set(args.modes) & set(SECURE_MODES):
            report.progress("starting a second palm-serve with tokens, TLS and CURVE")
            import tempfile

            child, secure_urls, secure = start_secure_server(args, threads, tempfile.mkdtemp(prefix="palm-bench-"))
            children.append(child)
        security = security_from_args(args) if args.server else None  # our own server is plain loopback
        sizes = _advertised(urls, inproc, security)
        result["meta"]["cameras"] = sizes
        cams, size = list(sizes), next(iter(sizes.values()))
        for n in args.concurrency:
            for mode in args.modes:
                flops = flops_by.get("served", {})
                if mode in ("grpc", "zmq", "pool", "front") and mode in urls:
                    report.progress(f"{mode} x{n}")
                    result["runs"].append(runs.run_client(urls[mode], mode, n, args.steps, args.warmup, args.encoding,
                                                          size, cams, security=security, **flops))
                elif mode in SPIN_MODES and SPIN_MODES[mode] in urls:
                    report.progress(f"{mode} x{n} (spin {args.spin_us} us)")
                    result["runs"].append(runs.run_client(urls[SPIN_MODES[mode]], mode, n, args.steps, args.warmup,
                                                          args.encoding, size, cams, security=security,
                                                          spin_us=args.spin_us, **flops))
                elif mode in SECURE_MODES and SECURE_MODES[mode] in secure_urls:
                    report.progress(f"{mode} x{n}")
                    result["runs"].append(runs.run_client(secure_urls[SECURE_MODES[mode]], mode, n, args.steps,
                                                          args.warmup, args.encoding, size, cams, security=secure,
                                                          **flops))
                elif mode == "openpi" and openpi_py and "ws" in urls:
                    report.progress(f"{mode} x{n}")
                    result["runs"].append(runs.run_openpi(openpi_py, urls["ws"], n, args.steps, args.warmup, size, cams,
                                                          **flops))
        if args.echo:
            report.progress("loopback echo floors")
            served = next((r for r in result["runs"] if r["mode"] in ("zmq", "grpc") and r["concurrency"] == 1), None)
            think_ms = served["server_ms"]["total"]["p50"] if served else None
            echo, ports = start_echo()
            children.append(echo)
            result["echo"] = runs_echo(args, ports, cams, size, openpi_py, think_ms)
        result["meta"]["load_avg_end"] = list(os.getloadavg())
        result["targets"] = report.targets(result)
    except Exception as exc:  # noqa: BLE001 - one readable line, then the server is stopped
        print(f"palm-bench: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        for child in children:
            child.close()
    report.print_tables(result)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1, default=float))
        print(f"wrote {args.json}")
    if args.plot:
        report.plot(result, args.plot)
        print(f"wrote {args.plot}")
    return 0


def start_replicas(args, threads: int, result: dict, children: list) -> dict[str, str]:
    """Our palm-serve replicas (and, with two or more, Envoy in front of them); the URLs by mode:
    grpc, zmq and ws of the first replica, pool over all of them, front."""
    grpc_urls: dict[str, str] = {}
    urls: dict[str, str] = {}
    for i in range(args.replicas):
        child, mine = start_server(args, threads, replica_id=f"r{i}" if args.replicas > 1 else None)
        children.append(child)
        result["meta"].setdefault("server_startup_s", float(mine.pop("_startup_s")))
        grpc_urls[f"r{i}"] = mine["grpc"]
        urls = urls or mine
    if args.replicas > 1:
        urls["pool"] = "grpc://" + ",".join(u.split("://", 1)[1] for u in grpc_urls.values())
        if "front" in args.modes:
            try:
                child, urls["front"] = start_front(grpc_urls)
                children.append(child)
            except FileNotFoundError as exc:
                result["notes"].append(f"front: skipped, {exc}")
    result["meta"]["server_urls"] = dict(urls)
    result["meta"]["replicas"] = args.replicas
    return urls


def _advertised(urls: dict, inproc: dict | None, security=None) -> dict[str, int]:
    """Camera name -> image size, from the server's metadata (or the in-process policy's spec)."""
    for scheme in ("zmq", "grpc"):
        if scheme in urls:
            with PolicyClient.connect(urls[scheme], wait_s=30.0, security=security) as client:
                return {c["name"]: int(c["height"]) for c in client.metadata["cameras"]}
    if inproc is not None:
        return dict(inproc["model"]["cameras"])
    raise ValueError("--server: a grpc:// or zmq:// URL is needed to learn the camera sizes")


def runs_echo(args, ports: dict[str, int], cams: list[str], size: int, openpi_py: str | None,
              think_ms: float | None) -> dict:
    """The echo floors of one Act request's bytes (concurrency 1), as the transports would send them;
    with `think_ms` (the served step's p50) also the floors of an echo that is busy that long."""
    obs = observation(cams, size, 0, runs.PROMPT)
    request = {"episode_id": "e" * 32, "seq": 1, "observation": {
        "images": [codec.encode_image(c, im, args.encoding.upper()) for c, im in obs["images"].items()],
        "state": codec.encode_tensor(obs["state"])}}
    zmq_bytes = msgpack.packb({"method": "Act", "request_id": 1, "params": request}, use_bin_type=True)
    grpc_bytes = wire.from_dict(request, pb.ActRequest).SerializeToString()
    steps, warmup = max(args.steps, 50), max(args.warmup, 10)
    out = {"zmq": {**runs.percentiles(zmq_echo(ports["zmq"], zmq_bytes, steps, warmup)), "bytes": len(zmq_bytes)},
           "grpc": {**runs.percentiles(grpc_echo(ports["grpc"], grpc_bytes, steps, warmup)), "bytes": len(grpc_bytes)}}
    if think_ms:  # the same echo, busy for the server's p50 step time before answering (figures exclude it)
        t_steps = max(10, min(steps, int(3000 / think_ms)))
        out["zmq+think"] = {**runs.percentiles(zmq_echo(ports["zmq"], zmq_bytes, t_steps, 2, think_ms)),
                            "bytes": len(zmq_bytes), "think_ms": think_ms}
        out["grpc+think"] = {**runs.percentiles(grpc_echo(ports["grpc"], grpc_bytes, t_steps, 2, think_ms)),
                             "bytes": len(grpc_bytes), "think_ms": think_ms}
        # the sync gRPC server against grpc.aio, each answering when a worker thread has thought (palm-serve's shape)
        for name, port in (("grpc+think+hop", ports["grpc"]), ("grpc-aio+think+hop", ports["grpc_aio"])):
            out[name] = {**runs.percentiles(grpc_echo(port, grpc_bytes, t_steps, 2, think_ms, hop=True)),
                         "bytes": len(grpc_bytes), "think_ms": think_ms}
    if openpi_py:
        r = runs.run_openpi(openpi_py, f"ws://127.0.0.1:{ports['ws']}", 1, steps, warmup, size, cams, echo=True)
        out["openpi"] = {**r["latency_ms"], "bytes": r["bytes"]["request"]}
    return out


if __name__ == "__main__":
    sys.exit(main())
