"""python -m palm_client URL: check a server and run one episode on blank cameras (a smoke test)."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from palm_client import PolicyClient, errors
from palm_client.security import add_connection_args, security_from_args
from palm_client.usage import UsageError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m palm_client", description=(
        "Connect to a PALM policy server, print its metadata, and run one episode of STEPS Acts on blank "
        "camera images (a smoke test of the server and the network path; prints each step's first action, "
        "progress, subtask and round-trip time)."))
    p.add_argument("url", help="grpc://HOST:PORT or zmq://HOST:PORT")
    p.add_argument("--steps", type=int, default=20, help="Acts to send (default: 20)")
    p.add_argument("--instruction", default="Put the pineapple on the white plate, the grape on the white bowl, "
                   "and the orange on the blue bowl.", help="the episode's instruction")
    p.add_argument("--wait-s", type=float, default=60.0, help="how long to wait for the server to come up (default: 60)")
    p.add_argument("--encoding", choices=["raw", "jpeg", "png"], default="raw", help="image encoding (default: raw)")
    p.add_argument("--health", action="store_true", help="only ask the health service: exit 0 when SERVING, else 1 "
                   "(the Docker HEALTHCHECK)")
    add_connection_args(p)
    args = p.parse_args(argv)
    try:
        security = security_from_args(args)
        if args.health:
            client = PolicyClient(args.url, security=security, timeout_s=4.0)
            status = client.health()
            print(status)
            return 0 if status == "SERVING" else 1
        client = PolicyClient.connect(args.url, wait_s=args.wait_s, encoding=args.encoding, security=security)
        m = client.metadata
        print(f"{args.url}: {m['model_name']} ({m['preset']}, {m['checkpoint_hash'][:12]}) health={client.health()} "
              f"cameras={[(c['name'], c['height'], c['width']) for c in m['cameras']]} chunk={m['chunk']}")
        ep = client.reset(args.instruction)
        images = {c["name"]: np.zeros((c["height"], c["width"], 3), np.uint8) for c in m["cameras"]}
        state = np.zeros(m["state_dim"], np.float32)
        for _ in range(args.steps):
            r = ep.act(images, state)
            action0 = [round(float(x), 3) for x in r.actions[0]]
            progress = [round(float(x), 2) for x in r.progress]
            print(f"seq={r.seq} action0={action0} progress={progress} "
                  f"subtask={r.subtask_index}/{r.subtask_count} server_ms={r.timings_ms['total']:.1f} rtt_ms={r.rtt_ms:.1f}")
        print(f"ended after {ep.end()} steps")
        client.close()
    except (errors.PolicyError, UsageError, ValueError) as err:
        print(f"python -m palm_client: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
