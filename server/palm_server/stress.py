"""palm-stress: palm-serve under load, faults and garbage, on loopback, bounded in time and count.

N episodes at once over gRPC and ZeroMQ (each its own client thread, each episode a unique
instruction), while a chaos thread
  - kills clients mid-Act (the Act is sent, the connection dropped) and resumes with a new client
    and the same seq, which must come back with that seq (a replay, or the answer in flight),
  - re-sends answered seqs, whose replies must equal the first ones bit for bit,
  - lets episodes idle past the TTL (expired) and opens idle ones (evicting others),
  - sends SIGTERM to the server and restarts it on the same ports,
and a garbage thread mixes in image bombs, malformed protobuf, ZeroMQ frame floods, huge states and
instructions. It prints lost replies (an Act sent while the server was up and never answered),
misrouted replies (another episode's or seq's), wrong replies (non-finite, misshapen, or a replay
that differs), INTERNAL answers (all four must be 0; the exit status is 1 otherwise), errors by
code, Act latency p50/p99, and the server's memory at start, every --sample-s and at the end.

    palm-stress --duration-s 30 --episodes 8            # a quick run
    palm-stress --duration-s 600 --episodes 16 --max-requests 100000 --json stress.json
"""

from __future__ import annotations

import argparse
import json
import random
import struct
import sys
import threading
import time
import zlib
from collections import Counter
from pathlib import Path

import numpy as np

from palm_client import PolicyClient, errors
from palm_client.serve_process import ServeProcess, free_port
from palm_client.usage import ArgumentParser, run_cli, sigterm_as_interrupt

PROG = "palm-stress"
HOST = "127.0.0.1"  # loopback only, by construction


# ------------------------------------------------------------------ bookkeeping
class Tally:
    """Thread-safe counts; `latency_ms` of OK Acts."""

    def __init__(self):
        self.lock = threading.Lock()
        self.counts: Counter = Counter()
        self.codes: Counter = Counter()
        self.latency_ms: list[float] = []
        self.notes: list[str] = []

    def add(self, key: str, n: int = 1, note: str | None = None) -> None:
        with self.lock:
            self.counts[key] += n
            if note and len(self.notes) < 20:
                self.notes.append(note)

    def code(self, code: str) -> None:
        with self.lock:
            self.codes[code] += 1
            self.counts["requests"] += 1

    def ok(self, ms: float) -> None:
        with self.lock:
            self.codes["OK"] += 1
            self.counts["requests"] += 1
            self.latency_ms.append(ms)


class ServerLife:
    """palm-serve on fixed loopback ports, restartable; `windows` are (stop_began, up_again) times."""

    def __init__(self, args: list[str], log_path: Path):
        self.ports = {"grpc": free_port(HOST), "zmq": free_port(HOST)}
        self.args = args + ["--grpc-port", str(self.ports["grpc"]), "--zmq-port", str(self.ports["zmq"])]
        self.log_path = log_path
        self.urls = {"grpc": f"grpc://{HOST}:{self.ports['grpc']}", "zmq": f"zmq://{HOST}:{self.ports['zmq']}"}
        self.up = threading.Event()
        self.windows: list[list[float]] = []
        self.proc: ServeProcess | None = None
        self.lives = 0

    def start(self) -> None:
        log = self.log_path.with_suffix(f".{self.lives}.log")
        self.proc = ServeProcess(self.args, log_path=log, env={"OMP_NUM_THREADS": "1"}).start()
        self.lives += 1
        if self.windows:
            self.windows[-1][1] = time.monotonic()
        self.up.set()

    def restart(self) -> None:
        self.windows.append([time.monotonic(), float("inf")])
        self.up.clear()
        self.proc.close()  # SIGTERM: the server answers what it accepted, then exits
        self.start()

    def overlaps_restart(self, t0: float, t1: float) -> bool:
        return any(a <= t1 and t0 <= b for a, b in self.windows)

    def rss_mb(self) -> float:
        try:
            with open(f"/proc/{self.proc.pid}/status") as f:
                return int(next(ln for ln in f if ln.startswith("VmRSS:")).split()[1]) / 1024
        except (OSError, StopIteration, TypeError):
            return float("nan")

    def close(self) -> None:
        if self.proc is not None:
            self.proc.close()


def observation(cameras: dict, k: int, seq: int) -> tuple[dict, np.ndarray]:
    rng = np.random.default_rng(k * 100_003 + seq)
    images = {n: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for n, (h, w) in cameras.items()}
    state = rng.normal(0, 0.1, 7).astype(np.float32)
    return images, state


# ------------------------------------------------------------------ the episode drivers
class Driver:
    def __init__(self, k: int, transport: str, life: ServerLife, tally: Tally, opts, stop: threading.Event):
        self.k, self.transport, self.life, self.tally, self.opts, self.stop = k, transport, life, tally, opts, stop
        self.rng = random.Random(opts.seed * 7919 + k)
        self.episodes = 0

    def client(self) -> PolicyClient:
        while not self.stop.is_set():
            self.life.up.wait(60)
            try:
                return PolicyClient.connect(self.life.urls[self.transport], timeout_s=self.opts.timeout_s, retries=0)
            except errors.PolicyError:
                time.sleep(0.2)
        raise SystemExit

    def run(self) -> None:
        try:
            client = self.client()
            while not self.stop.is_set():
                client = self.episode(client)
        except SystemExit:
            pass

    def _act(self, client, ep, seq):
        """One checked Act; returns the ActResult, or the error code."""
        images, state = observation(client.cameras, self.k * 1000 + self.episodes, seq)
        request = {"episode_id": ep.episode_id, "seq": seq, "observation": client.encode_observation(images, state)}
        t0 = time.monotonic()
        try:
            reply = client.transport.call("Act", request, self.opts.timeout_s)
        except errors.DeadlineExceeded as err:
            if self.life.overlaps_restart(t0, time.monotonic()):
                self.tally.add("unanswered_across_restart")
            else:
                self.tally.add("lost", note=f"{self.transport} Act seq={seq}: {err.message[:120]}")
            return "LOST"
        except errors.PolicyError as err:
            self.tally.code(err.code)
            if err.code == "INTERNAL":
                self.tally.add("internal", note=err.message[:200])
            return err.code
        self.tally.ok((time.monotonic() - t0) * 1000)
        if reply.get("episode_id") != ep.episode_id or reply.get("seq") != seq:
            self.tally.add(
                "misrouted", note=f"sent {ep.episode_id}/{seq}, got {reply.get('episode_id')}/{reply.get('seq')}"
            )
            return "MISROUTED"
        actions = np.frombuffer(reply["actions"]["data"], np.float32)
        progress = np.frombuffer(reply["progress"]["data"], np.float32)
        if actions.size != 21 or progress.size != 3 or not (np.isfinite(actions).all() and np.isfinite(progress).all()):
            self.tally.add("wrong", note=f"bad actions/progress for {ep.episode_id}/{seq}")
            return "WRONG"
        return reply

    def episode(self, client: PolicyClient) -> PolicyClient:
        o = self.opts
        self.episodes += 1
        try:
            ep = client.reset(
                f"stress task {self.k}.{self.episodes}: put fruit {self.rng.random():.6f} away",
                seed=self.k * 1000 + self.episodes,
            )
        except errors.PolicyError as err:
            self.tally.code(err.code)
            if err.code == "INTERNAL":
                self.tally.add("internal", note=err.message[:200])
            time.sleep(0.05)
            return client if err.code != "DEADLINE_EXCEEDED" else self.client()
        self.tally.code("OK")
        last = None
        for seq in range(self.rng.randint(5, o.max_steps)):
            if self.stop.is_set():
                break
            roll = self.rng.random()
            if roll < o.kill_p:  # kill this client mid-Act; a new one resumes with the same seq
                self._abandon(client, ep, seq)
                client.close()
                client = self.client()
                ep.client = client
            elif roll < o.kill_p + o.idle_p:
                time.sleep(o.ttl_s + 0.5)  # let the episode expire
            reply = self._act(client, ep, seq)
            if isinstance(reply, dict) and last is not None and self.rng.random() < o.replay_p:
                again = self._act(client, ep, seq)  # a retry of an answered seq: the same bits
                if isinstance(again, dict) and again["actions"]["data"] != reply["actions"]["data"]:
                    self.tally.add("wrong", note=f"replay of {ep.episode_id}/{seq} differs")
            if not isinstance(reply, dict):
                if reply in ("NOT_FOUND", "UNAVAILABLE", "LOST"):
                    if reply != "NOT_FOUND":
                        time.sleep(0.2)  # a restarting server: do not spin on its refusals
                        self.life.up.wait(60)
                    return client if reply != "LOST" else self.client()
                continue  # RESOURCE_EXHAUSTED, FAILED_PRECONDITION: try the next step
            last = reply
        try:
            client.transport.call("EndEpisode", {"episode_id": ep.episode_id}, o.timeout_s)
        except errors.PolicyError:
            pass
        return client

    def _abandon(self, client: PolicyClient, ep, seq: int) -> None:
        """Send the Act on a throwaway connection and drop it before the answer (a killed client)."""
        self.tally.add("clients_killed")
        try:
            doomed = PolicyClient(self.life.urls[self.transport], timeout_s=0.001, retries=0)
            doomed.cameras = client.cameras
            images, state = observation(client.cameras, self.k * 1000 + self.episodes, seq)
            req = {"episode_id": ep.episode_id, "seq": seq, "observation": client.encode_observation(images, state)}
            try:
                doomed.transport.call("Act", req, 0.001)
            except errors.PolicyError:
                pass
            doomed.close()
        except (errors.PolicyError, ValueError):
            pass


# ------------------------------------------------------------------ garbage and churn
def _png_bomb(side: int = 4000) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = b"\x00" * (1 + 3 * side)
    idat = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", idat)
        + chunk(b"IEND", b"")
    )


def garbage(life: ServerLife, tally: Tally, opts, stop: threading.Event) -> None:
    """Bombs and garbage, one every --garbage-every-s; every answer must be a clean error."""
    import grpc
    import zmq

    bomb = _png_bomb()
    rng = random.Random(opts.seed)
    while not stop.wait(opts.garbage_every_s):
        if not life.up.is_set():
            continue
        kind = rng.choice(["bomb", "protobuf", "frames", "zmq-bytes", "state", "instruction"])
        tally.add(f"garbage_{kind}")
        try:
            if kind == "protobuf":
                ch = grpc.insecure_channel(life.urls["grpc"].removeprefix("grpc://"))
                call = ch.unary_unary(
                    "/palm.v1.PolicyService/Act", request_serializer=lambda b: b, response_deserializer=lambda b: b
                )
                try:
                    call(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))), timeout=opts.timeout_s)
                    code = "OK"
                except grpc.RpcError as exc:
                    code = exc.code().name
                ch.close()
            elif kind in ("frames", "zmq-bytes"):
                s = zmq.Context.instance().socket(zmq.DEALER)
                s.setsockopt(zmq.LINGER, 0)
                s.connect(life.urls["zmq"].replace("zmq://", "tcp://"))
                if kind == "frames":
                    s.send_multipart([b"x" * 2**20] * 3 + [b"\x80"])
                else:
                    s.send(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
                if s.poll(int(opts.timeout_s * 1000)):
                    import msgpack

                    code = msgpack.unpackb(s.recv_multipart()[-1], raw=False).get("error", {}).get("code", "OK")
                else:
                    code = (
                        "LOST"
                        if not life.overlaps_restart(time.monotonic() - opts.timeout_s, time.monotonic())
                        else "RESTART"
                    )
                s.close(0)
            else:
                transport = rng.choice(["grpc", "zmq"])
                c = PolicyClient.connect(life.urls[transport], timeout_s=opts.timeout_s, retries=0)
                try:
                    if kind == "instruction":
                        c.reset("x" * (4 * 2**20))
                        code = "OK"
                    else:
                        ep = c.reset("garbage episode")
                        images, state = observation(c.cameras, 0, 0)
                        req = {
                            "episode_id": ep.episode_id,
                            "seq": 0,
                            "observation": c.encode_observation(images, state),
                        }
                        if kind == "bomb":
                            req["observation"]["images"][0].update(encoding="PNG", data=bomb)
                        else:
                            req["observation"]["state"]["data"] = np.full(7, 1e30, np.float32).tobytes()
                        try:
                            c.transport.call("Act", req, opts.timeout_s)
                            code = "OK"
                        finally:
                            c.transport.call("EndEpisode", {"episode_id": ep.episode_id}, opts.timeout_s)
                except errors.PolicyError as err:
                    code = err.code
                finally:
                    c.close()
        except errors.PolicyError as err:
            code = err.code
        if code in ("INTERNAL", "UNKNOWN", "OK", "LOST"):
            tally.add("garbage_unclean", note=f"garbage {kind}: {code}")
        tally.code(code if code not in ("RESTART",) else "UNAVAILABLE")


def churn(life: ServerLife, tally: Tally, opts, stop: threading.Event) -> None:
    """Open idle episodes now and then, so a full server evicts the least recently used."""
    while not stop.wait(opts.churn_every_s):
        if not life.up.is_set():
            continue
        try:
            with PolicyClient.connect(life.urls["grpc"], timeout_s=opts.timeout_s, retries=0) as c:
                c.reset("an idle episode nobody steps")
                tally.add("idle_episodes_opened")
        except errors.PolicyError as err:
            tally.code(err.code)


def reset_burst(life: ServerLife, n: int, timeout_s: float) -> dict:
    """n Reset + EndEpisode pairs with unique instructions (two clients at once), memory before and after;
    the first tenth warms the server up and is not counted in the growth."""
    t0 = time.monotonic()
    warm = max(1, n // 10)
    marks = {}

    def body(k: int, count: int, offset: int) -> None:
        with PolicyClient.connect(life.urls["grpc"], timeout_s=timeout_s) as c:
            for i in range(count):
                ep = c.reset(f"unique instruction {offset + i} of client {k}: put item {offset + i} in bin {k}")
                ep.end()

    for phase, (count, offset) in (("warm", (warm // 2, 0)), ("run", ((n - warm) // 2, warm))):
        threads = [threading.Thread(target=body, args=(k, count, offset)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        marks[phase] = life.rss_mb()
    before, after = marks["warm"], marks["run"]
    return {
        "episodes": n,
        "wall_s": round(time.monotonic() - t0, 1),
        "rss_before_mb": before,
        "rss_after_mb": after,
        "growth_pct": 100 * (after - before) / before,
    }


# ------------------------------------------------------------------ the run
def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=60.0, help="stop after this long (default: 60)")
    p.add_argument("--max-requests", type=int, default=100_000, help="stop after this many answered requests")
    p.add_argument("--episodes", type=int, default=8, help="episodes at once, half over gRPC, half over ZeroMQ")
    p.add_argument("--max-steps", type=int, default=40, help="most Acts per episode (default: 40)")
    p.add_argument("--restart-every-s", type=float, default=20.0, help="SIGTERM and restart the server (0: never)")
    p.add_argument("--kill-p", type=float, default=0.02, help="chance per Act that the client is killed mid-Act")
    p.add_argument("--replay-p", type=float, default=0.05, help="chance per Act that an answered seq is re-sent")
    p.add_argument("--idle-p", type=float, default=0.003, help="chance per Act that the episode idles past the TTL")
    p.add_argument("--ttl-s", type=float, default=2.0, help="the server's --episode-ttl-s (default: 2)")
    p.add_argument("--max-episodes", type=int, default=None, help="the server's --max-episodes (default: episodes+4)")
    p.add_argument("--garbage-every-s", type=float, default=0.5, help="one bomb or garbage request this often")
    p.add_argument("--churn-every-s", type=float, default=2.0, help="open one idle episode this often")
    p.add_argument("--timeout-s", type=float, default=20.0, help="client timeout of every call (default: 20)")
    p.add_argument("--sample-s", type=float, default=10.0, help="sample the server's memory this often")
    p.add_argument(
        "--resets",
        type=int,
        default=0,
        help="first, this many Reset/EndEpisode pairs, each with a "
        "unique instruction, and the server's memory before and after (the embedding cache is bounded)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--log-dir", default=None, help="server logs here (default: a temporary directory)")
    return p


def run(opts) -> dict:
    import tempfile

    log_dir = Path(opts.log_dir or tempfile.mkdtemp(prefix="palm-stress-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    max_episodes = opts.max_episodes or opts.episodes + 4
    life = ServerLife(
        [
            "--preset",
            "tiny",
            "--random-init",
            "--max-episodes",
            str(max_episodes),
            "--episode-ttl-s",
            str(opts.ttl_s),
            "--log-level",
            "warning",
        ],
        log_dir / "server",
    )
    tally = Tally()
    stop = threading.Event()
    try:  # the server stops whatever ends the run (an error, Ctrl-C, SIGTERM)
        life.start()
        resets = reset_burst(life, opts.resets, opts.timeout_s) if opts.resets else None
        memory = [{"t_s": 0.0, "requests": 0, "rss_mb": life.rss_mb(), "server_life": life.lives}]
        threads = [
            threading.Thread(
                target=Driver(k, "grpc" if k % 2 == 0 else "zmq", life, tally, opts, stop).run, daemon=True
            )
            for k in range(opts.episodes)
        ]
        threads += [
            threading.Thread(target=garbage, args=(life, tally, opts, stop), daemon=True),
            threading.Thread(target=churn, args=(life, tally, opts, stop), daemon=True),
        ]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        next_restart = t0 + opts.restart_every_s if opts.restart_every_s > 0 else float("inf")
        next_sample = t0 + opts.sample_s
        while time.monotonic() - t0 < opts.duration_s and tally.counts["requests"] < opts.max_requests:
            time.sleep(0.2)
            now = time.monotonic()
            if now >= next_sample:
                memory.append(
                    {
                        "t_s": round(now - t0, 1),
                        "requests": tally.counts["requests"],
                        "rss_mb": life.rss_mb(),
                        "server_life": life.lives,
                    }
                )
                next_sample = now + opts.sample_s
            if now >= next_restart:
                life.restart()
                tally.add("server_restarts")
                next_restart = time.monotonic() + opts.restart_every_s
        memory.append(
            {
                "t_s": round(time.monotonic() - t0, 1),
                "requests": tally.counts["requests"],
                "rss_mb": life.rss_mb(),
                "server_life": life.lives,
            }
        )
        stop.set()
        life.up.set()
        for t in threads:
            t.join(opts.timeout_s + opts.ttl_s + 5)
        wall = time.monotonic() - t0
    finally:
        stop.set()
        life.close()
    lat = np.asarray(tally.latency_ms) if tally.latency_ms else np.zeros(1)
    c = tally.counts
    return {
        "wall_s": round(wall, 1),
        "requests": c["requests"],
        "lost": c["lost"],
        "misrouted": c["misrouted"],
        "wrong": c["wrong"],
        "internal": c["internal"],
        "garbage_unclean": c["garbage_unclean"],
        "unanswered_across_restart": c["unanswered_across_restart"],
        "codes": dict(tally.codes),
        "act_p50_ms": round(float(np.percentile(lat, 50)), 2),
        "act_p99_ms": round(float(np.percentile(lat, 99)), 2),
        "server_restarts": c["server_restarts"],
        "clients_killed": c["clients_killed"],
        "idle_episodes_opened": c["idle_episodes_opened"],
        "garbage": {
            k.removeprefix("garbage_"): v for k, v in c.items() if k.startswith("garbage_") and k != "garbage_unclean"
        },
        "memory": memory,
        "resets": resets,
        "notes": tally.notes,
        "server_logs": str(log_dir),
    }


def report(r: dict) -> str:
    lines = [
        f"{PROG}: {r['requests']} requests in {r['wall_s']} s, {r['server_restarts']} server restarts, "
        f"{r['clients_killed']} clients killed, {r['idle_episodes_opened']} idle episodes opened",
        f"  lost {r['lost']}  misrouted {r['misrouted']}  wrong {r['wrong']}  INTERNAL {r['internal']}  "
        f"unclean garbage answers {r['garbage_unclean']}  (all must be 0)",
        f"  unanswered while a restart was under way: {r['unanswered_across_restart']}",
        "  answers by code: " + ", ".join(f"{k} {v}" for k, v in sorted(r["codes"].items(), key=lambda kv: -kv[1])),
        f"  Act latency p50 {r['act_p50_ms']} ms, p99 {r['act_p99_ms']} ms",
        "  garbage sent: " + ", ".join(f"{k} {v}" for k, v in sorted(r["garbage"].items())),
        "  server memory (MB): "
        + ", ".join(f"{m['rss_mb']:.0f}@{m['requests']} (life {m['server_life']})" for m in r["memory"]),
    ]
    if r.get("resets"):
        b = r["resets"]
        lines.append(
            f"  {b['episodes']} Reset/EndEpisode with unique instructions in {b['wall_s']} s: server memory "
            f"{b['rss_before_mb']:.0f} -> {b['rss_after_mb']:.0f} MB ({b['growth_pct']:+.1f}%)"
        )
    lines += [f"  note: {n}" for n in r["notes"]]
    return "\n".join(lines)


def failed(r: dict) -> bool:
    return bool(r["lost"] or r["misrouted"] or r["wrong"] or r["internal"] or r["garbage_unclean"])


def main_args(argv: list[str] | None = None) -> int:
    opts = build_parser().parse_args(argv)
    r = run(opts)
    print(report(r), flush=True)
    if opts.json:
        Path(opts.json).write_text(json.dumps(r, indent=2))
    return 1 if failed(r) else 0


def main(argv: list[str] | None = None) -> int:
    with sigterm_as_interrupt():  # SIGTERM stops the palm-serve it started, as Ctrl-C does
        return run_cli(PROG, main_args, argv)


if __name__ == "__main__":
    sys.exit(main())
