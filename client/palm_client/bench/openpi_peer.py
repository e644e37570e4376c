"""The openpi side of palm-bench: run by the openpi virtual environment's Python, as a script.

    .venv-openpi/bin/python openpi_peer.py --url ws://127.0.0.1:8000 --size 224 --steps 50

It imports nothing of this project (the venv has openpi-client 0.1.2 and numpy 1.x only): the
observation is built here with the same layout palm-bench sends over gRPC and ZeroMQ (one uint8
(size, size, 3) image per camera, a float32 (7,) state, the prompt), and each of `--concurrency`
threads drives its own `openpi_client.websocket_client_policy.WebsocketClientPolicy`, the real
client, in a closed loop. `--echo` sends the same observation to palm-bench's websocket echo
server instead (openpi's wire format with no policy behind it: the floor). One JSON object goes
to stdout: per-Act round trips, the server's `server_timing` per Act, bytes, the timed wall time.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np


def observation(cameras: list[str], size: int, seed: int, prompt: str) -> dict:
    """A smooth synthetic frame per camera (JPEG-friendly like a real one), as palm-bench makes it."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    images = {}
    for i, cam in enumerate(cameras):
        base = np.stack([np.sin(6 * xx + i), np.cos(5 * yy - i), np.sin(4 * (xx + yy))], axis=-1)
        noise = rng.normal(0, 0.05, base.shape)
        images[cam] = np.clip((base * 0.5 + 0.5 + noise) * 255, 0, 255).astype(np.uint8)
    state = rng.normal(0, 0.1, 7).astype(np.float32)
    return {"images": images, "state": state, "prompt": prompt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", required=True, help="ws://HOST:PORT of palm-serve --ws-port (or the echo server)")
    ap.add_argument("--cameras", default="base,wrist", help="camera names, comma-separated")
    ap.add_argument("--size", type=int, required=True, help="image height = width, as the server advertises")
    ap.add_argument("--concurrency", type=int, default=1, help="episodes (threads, one connection each)")
    ap.add_argument("--steps", type=int, default=50, help="timed Acts per episode")
    ap.add_argument("--warmup", type=int, default=5, help="untimed Acts per episode first")
    ap.add_argument("--prompt", default="put the pineapple on the white plate")
    ap.add_argument("--echo", action="store_true", help="the server is an echo: no server_timing in replies")
    args = ap.parse_args()
    # imported here so palm-bench can import observation() from this file without openpi-client
    from openpi_client import msgpack_numpy
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    cameras = args.cameras.split(",")
    n = args.concurrency
    barrier = threading.Barrier(n + 1)
    rtts: list[list[float]] = [[] for _ in range(n)]
    timings: list[list[dict]] = [[] for _ in range(n)]
    sizes: dict[str, int] = {}
    errors: list[str] = []

    def episode(k: int) -> None:
        try:
            policy = WebsocketClientPolicy(args.url)
            obs = observation(cameras, args.size, k, f"{args.prompt} (episode {k})")
            if k == 0:
                sizes["request"] = len(msgpack_numpy.packb(obs))
            for i in range(args.warmup + args.steps):
                if i == args.warmup:
                    barrier.wait()
                t0 = time.perf_counter()
                reply = policy.infer(obs)
                rtt = (time.perf_counter() - t0) * 1e3
                if i >= args.warmup:
                    rtts[k].append(rtt)
                    if not args.echo:
                        timings[k].append({key: float(v) for key, v in reply["server_timing"].items()})
            if k == 0:
                sizes["response"] = len(msgpack_numpy.packb(reply))
        except BaseException as exc:  # noqa: BLE001 - reported in the JSON, the bench shows it
            errors.append(f"episode {k}: {type(exc).__name__}: {exc}")
            barrier.abort()

    threads = [threading.Thread(target=episode, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    try:
        barrier.wait()
        start = time.perf_counter()
    except threading.BrokenBarrierError:
        start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    print(json.dumps({"rtt_ms": rtts, "server_timing": timings, "bytes": sizes, "wall_s": wall, "errors": errors,
                      "numpy": np.__version__}))


if __name__ == "__main__":
    main()
