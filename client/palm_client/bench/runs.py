"""One measured run per (mode, concurrency): closed-loop episodes, then one summary dict.

A run opens `concurrency` episodes, each a thread (or, inproc, a slot in one `step_batch`) that
sends `warmup` untimed Acts, waits for the others at a barrier, then `steps` timed Acts, each
after the previous answer. Its summary (see `summarize`) is what palm-bench prints and writes.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from palm_client import PolicyClient
from palm_client.bench.openpi_peer import observation
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_client import wire
from palm_client.contract import ENCODER_RUNTIMES, SERVING_DTYPES

STAGES = ("queue", "decode", "encode", "backbone", "sampling", "total")
PROMPT = "put the pineapple on the white plate"


def parse_variant(name: str) -> tuple[str, bool, str, bool]:
    """An inproc variant DTYPE[-uncached][-compiled][-RUNTIME] -> (dtype, cached, encoder runtime,
    compiled sampling), e.g. "int8-dynamic-onnx" -> ("int8-dynamic", True, "onnx", False),
    "fp32-compiled" -> ("fp32", True, "torch", True); ValueError when it is not one."""
    rest, cached, runtime = name, True, "torch"
    for candidate in sorted(ENCODER_RUNTIMES, key=len, reverse=True):  # "-onnx-int8" before "-onnx"
        if candidate != "torch" and rest.endswith("-" + candidate):
            rest, runtime = rest.removesuffix("-" + candidate), candidate
            break
    compiled = rest.endswith("-compiled")
    rest = rest.removesuffix("-compiled")
    if rest.endswith("-uncached"):
        rest, cached = rest.removesuffix("-uncached"), False
    if rest not in SERVING_DTYPES:
        raise ValueError(
            f"expected DTYPE[-uncached][-compiled][-onnx|-onnx-int8] with DTYPE one of {', '.join(SERVING_DTYPES)}, "
            f"got {name[:60]!r}"
        )
    return rest, cached, runtime, compiled


def variant_name(dtype: str, encoder_runtime: str = "torch", compiled: bool = False) -> str:
    """The inproc variant of a served configuration (its dtype, compiled stages or not, encoder runtime)."""
    return dtype + ("-compiled" if compiled else "") + ("" if encoder_runtime == "torch" else "-" + encoder_runtime)


PEER_SCRIPT = Path(__file__).with_name("openpi_peer.py")


def percentiles(values) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {k: float("nan") for k in ("p50", "p90", "p99", "max", "mean")}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max()), "mean": float(a.mean())}


def summarize(mode: str, concurrency: int, latency_ms: list[float], server: list[dict], wall_s: float,
              request_bytes: int, response_bytes: int, flops_per_act: float | None = None,
              matmul_gflops: float | None = None, rtt_ms: list[float] | None = None) -> dict:
    """latency_ms: the client's wall time per Act; server: the server's timings per Act (ms, STAGES)."""
    n = len(latency_ms)
    totals = [t.get("total", float("nan")) for t in server]
    out = {
        "mode": mode, "concurrency": concurrency, "acts": n, "wall_s": wall_s,
        "throughput_acts_s": n / wall_s if wall_s > 0 else float("nan"),
        "latency_ms": percentiles(latency_ms),
        "server_ms": {s: percentiles([t[s] for t in server if s in t]) for s in STAGES if any(s in t for t in server)},
        "batch_size_mean": float(np.mean([t.get("batch_size", 1) for t in server])) if server else float("nan"),
        "overhead_ms": percentiles([lat - tot for lat, tot in zip(latency_ms, totals)]) if server else percentiles([]),
        "bytes": {"request": int(request_bytes), "response": int(response_bytes)},
        "samples_ms": [round(x, 4) for x in latency_ms],
        "overhead_samples_ms": [round(lat - tot, 4) for lat, tot in zip(latency_ms, totals)] if server else [],
    }
    if rtt_ms is not None:
        out["rtt_ms"] = percentiles(rtt_ms)
    if flops_per_act:
        out["flops_per_act"] = flops_per_act
        rate = flops_per_act * out["throughput_acts_s"] / 1e9
        out["model_gflops_per_s"] = rate
        if matmul_gflops:
            out["matmul_fraction"] = rate / matmul_gflops
    return out


class _Loop:
    """`concurrency` threads, each running `episode(k, timed)` where `timed()` is called at the barrier."""

    def __init__(self, concurrency: int):
        self.n = concurrency
        self.barrier = threading.Barrier(concurrency + 1)
        self.errors: list[BaseException] = []

    def run(self, episode) -> float:
        def body(k: int) -> None:
            try:
                episode(k, self.barrier.wait)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                self.errors.append(exc)
                self.barrier.abort()

        threads = [threading.Thread(target=body, args=(k,), daemon=True) for k in range(self.n)]
        for t in threads:
            t.start()
        try:
            self.barrier.wait()
        except threading.BrokenBarrierError:
            pass
        start = time.perf_counter()
        for t in threads:
            t.join()
        if self.errors:
            raise self.errors[0]
        return time.perf_counter() - start


def _request_sizes(client: PolicyClient, mode: str, request: dict, route: str = "") -> tuple[int, int]:
    """Bytes of one Act request and of its answer (a replay of the last seq: no model step)."""
    reply = client.transport.call("Act", request, 10.0, route=route)
    if mode.startswith("grpc") or mode in ("pool", "front"):  # the pool and the front speak gRPC
        return wire.from_dict(request, pb.ActRequest).ByteSize(), wire.from_dict(reply, pb.ActResponse).ByteSize()
    envelope = {"method": "Act", "request_id": 1, "params": request}
    return len(msgpack.packb(envelope, use_bin_type=True)), len(msgpack.packb({"request_id": 1, "result": reply},
                                                                                use_bin_type=True))


def run_client(url: str, mode: str, concurrency: int, steps: int, warmup: int, encoding: str, size: int,
               cameras: list[str], security=None, spin_us: int = 0, **flops) -> dict:
    """`mode` grpc or zmq (or pool, front: gRPC over many replicas): full round trips through palm-serve
    with `palm_client.PolicyClient` (`security`: a palm_client.security.ClientSecurity for a protected server;
    `spin_us`: the client polls tightly near the expected answer, ZeroMQ only)."""
    lat: list[list[float]] = [[] for _ in range(concurrency)]
    rtt: list[list[float]] = [[] for _ in range(concurrency)]
    server: list[list[dict]] = [[] for _ in range(concurrency)]
    sizes: dict[str, int] = {}

    def episode(k: int, timed) -> None:
        obs = observation(cameras, size, k, PROMPT)
        with PolicyClient.connect(url, wait_s=10.0, encoding=encoding, security=security, spin_us=spin_us) as client:
            with client.reset(f"{PROMPT} (episode {k})", seed=k) as ep:
                for i in range(warmup + steps):
                    if i == warmup:
                        timed()
                    t0 = time.perf_counter()
                    r = ep.act(obs["images"], obs["state"])
                    if i >= warmup:
                        lat[k].append((time.perf_counter() - t0) * 1e3)
                        rtt[k].append(r.rtt_ms)
                        server[k].append(r.timings_ms)
                if k == 0:
                    last = {"episode_id": ep.episode_id, "seq": ep.seq - 1,
                            "observation": client.encode_observation(obs["images"], obs["state"])}
                    sizes["request"], sizes["response"] = _request_sizes(ep.client, mode, last, ep.replica_id)

    wall = _Loop(concurrency).run(episode)
    return summarize(mode, concurrency, sum(lat, []), sum(server, []), wall, sizes["request"], sizes["response"],
                     rtt_ms=sum(rtt, []), **flops)


def run_openpi(python: str, url: str, concurrency: int, steps: int, warmup: int, size: int, cameras: list[str],
               echo: bool = False, mode: str = "openpi", **flops) -> dict:
    """The real openpi-client (in its own venv) against our --ws-port (or the websocket echo)."""
    cmd = [python, str(PEER_SCRIPT), "--url", url, "--size", str(size), "--cameras", ",".join(cameras),
           "--concurrency", str(concurrency), "--steps", str(steps), "--warmup", str(warmup), "--prompt", PROMPT]
    if echo:
        cmd.append("--echo")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"openpi peer ({python}) failed with exit code {proc.returncode}: {proc.stderr.strip()[-2000:]}")
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    if data["errors"]:
        raise RuntimeError(f"openpi peer: {data['errors'][0]}")
    server = []
    for t in sum(data["server_timing"], []):
        row = {k[:-3]: v for k, v in t.items() if k.endswith("_ms")}
        row["total"] = row.pop("infer", float("nan"))
        row["batch_size"] = t.get("batch_size", 1)
        server.append(row)
    rtt = sum(data["rtt_ms"], [])
    return summarize(mode, concurrency, rtt, server, data["wall_s"], data["bytes"].get("request", 0),
                     data["bytes"].get("response", 0), **flops)
