"""palm-serve: serve a PALM policy over gRPC, ZeroMQ (and optionally openpi's websocket protocol)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from pydantic import ValidationError

from palm_client.contract import ENCODER_RUNTIMES, READY_PREFIX, SERVING_DTYPES
from palm_client.cores import model_threads, usable_cores
from palm_client.usage import ArgumentParser, UsageError, flag_first, from_validation_error, run_cli
from palm_server.config import ServerConfig

DESCRIPTION = """\
Serve a PALM policy. The server keeps one 7-step observation history per episode: clients call
Reset once per episode, then Act with each newest observation and get the next action chunk
(3 steps of 7-DoF end-effector deltas), the progress within the current subtask and the subtask
index. Requests from many clients are micro-batched into one model step.

What to serve (one of):
  palm-serve                                 the trained checkpoint shipped with the package
  palm-serve --ckpt DIR                      a checkpoint directory (config.json + model.safetensors)
  palm-serve --preset tiny --random-init     random weights (trying the service, benchmarks)

Transports (0 turns one off): gRPC palm.v1.PolicyService with grpc.health.v1 (SERVING once warmed
up) and reflection; ZeroMQ ROUTER with msgpack maps mirroring the proto (README: "ZeroMQ wire
format"); an openpi-compatible websocket with --ws-port; Prometheus /metrics with --metrics-port.

A --config FILE (YAML or JSON) may set any of these options by its long name (dashes or
underscores); flags given on the command line win. SIGTERM/SIGINT finish the requests in flight,
then exit. SIGHUP re-reads --auth-token-file and --curve-clients-dir (revoking a credential
without a restart). SIGUSR1 drains: no new episodes (Reset answers UNAVAILABLE "draining", the gRPC health
name palm.v1.Placement turns NOT_SERVING), the open ones are served until they end or expire, then
the server exits 0.
"""

EPILOG = """\
examples:
  palm-serve --preset tiny --random-init
  palm-serve --ckpt runs/fruit/ckpt --device cuda --dtype bf16 --max-batch 16 --metrics-port 9090
  palm-serve --config serve.yaml --grpc-port 50052
"""


def build_parser() -> argparse.ArgumentParser:
    f = ServerConfig.model_fields
    p = ArgumentParser(prog="palm-serve", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)

    def add(group, name: str, **kw):
        field = f[name]
        # a field whose default is None says in its description where the value comes from instead
        kw.setdefault("help", field.description if field.default is None else f"{field.description} (default: {field.default})")
        group.add_argument("--" + name.replace("_", "-"), dest=name, default=None, **kw)

    what = p.add_argument_group("model")
    add(what, "ckpt", metavar="DIR", help="serve this checkpoint directory (config.json + model.safetensors); "
        "without --ckpt or --preset, the trained checkpoint shipped with the package")
    add(what, "preset", choices=["tiny", "paper"], help="model size preset, with --random-init")
    what.add_argument("--random-init", dest="random_init", nargs="?", const=True, default=None, metavar="PRESET",
                      help="serve random weights of --preset instead of a checkpoint (--random-init PRESET is "
                           "the same as --preset PRESET --random-init)")
    add(what, "seed", type=int, help="weight seed for --random-init (default: 0)")
    add(what, "device", metavar="DEV", help="torch device: cpu, cuda, cuda:1 ... (default: cpu)")
    add(what, "dtype", choices=list(SERVING_DTYPES))
    add(what, "encoder_runtime", choices=list(ENCODER_RUNTIMES))
    add(what, "encoder_cache", metavar="DIR")
    what.add_argument("--compile", dest="compile", action="store_true", default=None,
                      help=f"{f['compile'].description} (default: off)")
    add(what, "compile_cache", metavar="DIR")
    add(what, "vision_weights", metavar="FILE")
    add(what, "text_dir", metavar="DIR")
    add(what, "noise_scale", type=float, metavar="S")
    add(what, "sample_draws", type=int, metavar="N")
    add(what, "threads", type=int, metavar="N")
    net = p.add_argument_group("transports")
    add(net, "host")
    add(net, "grpc_port", type=int, metavar="PORT")
    add(net, "zmq_port", type=int, metavar="PORT")
    add(net, "ws_port", type=int, metavar="PORT")
    add(net, "metrics_port", type=int, metavar="PORT")
    add(net, "grpc_workers", type=int, metavar="N")
    add(net, "max_message_bytes", type=int, metavar="BYTES")
    batch = p.add_argument_group("batching")
    add(batch, "max_batch", type=int, metavar="N")
    add(batch, "max_wait_ms", type=float, metavar="MS")
    add(batch, "max_queue", type=int, metavar="N")
    eps = p.add_argument_group("episodes and subtasks")
    add(eps, "max_episodes", type=int, metavar="N")
    add(eps, "on_full", choices=["evict_lru", "reject"])
    add(eps, "episode_ttl_s", type=float, metavar="S")
    add(eps, "max_instruction_chars", type=int, metavar="N")
    add(eps, "max_subtasks", type=int, metavar="N")
    add(eps, "progress_threshold", type=float, metavar="PHI")
    add(eps, "min_subtask_steps", type=int, metavar="N")
    add(eps, "progress_confirm_acts", type=int, metavar="N")
    add(eps, "done_confirm_acts", type=int, metavar="N")
    add(eps, "stall_acts", type=int, metavar="N")
    add(eps, "stall_noise_scale", type=float, metavar="S")
    sec = p.add_argument_group("security (README \"Security\"): a host beyond loopback needs TLS/CURVE and tokens")
    add(sec, "auth_token_file", metavar="FILE")
    add(sec, "tls_cert", metavar="PEM")
    add(sec, "tls_key", metavar="PEM")
    add(sec, "tls_client_ca", metavar="PEM")
    add(sec, "curve_secret_key", metavar="FILE")
    add(sec, "curve_clients_dir", metavar="DIR")
    sec.add_argument("--reflection", dest="reflection", action=argparse.BooleanOptionalAction, default=None,
                     help=f"{f['reflection'].description}")
    sec.add_argument("--insecure", dest="insecure", action="store_true", default=None,
                     help=f"{f['insecure'].description} (logged at start)")
    for name in ("max_episodes_per_credential", "max_inflight_per_credential"):
        add(sec, name, type=int, metavar="N", help=f[name].description)
    add(sec, "max_ws_connections", type=int, metavar="N")
    many = p.add_argument_group("one replica of many (README \"Scaling out\")")
    add(many, "replica_id", metavar="NAME")
    p.add_argument("--config", metavar="FILE", help="YAML or JSON file of the options above")
    add(p, "log_level", choices=["debug", "info", "warning", "error"])
    return p


def load_config(argv: list[str] | None = None) -> ServerConfig:
    args = vars(build_parser().parse_args(argv))
    path = args.pop("config")
    overrides = {k: v for k, v in args.items() if v is not None}
    if isinstance(overrides.get("random_init"), str):  # --random-init PRESET
        if overrides.setdefault("preset", overrides["random_init"]) != overrides["random_init"]:
            raise UsageError("--random-init", f"names preset {overrides['random_init']}, --preset says {overrides['preset']}")
        overrides["random_init"] = True
    try:
        return ServerConfig.from_file(path, **overrides) if path else ServerConfig(**overrides)
    except ValidationError as exc:  # name the flag, or the key of the --config file that set it
        field = str((exc.errors()[0].get("loc") or ("",))[0])
        raise from_validation_error(exc, file=path if path and field and field not in overrides else None) from None
    except OSError as exc:
        raise UsageError("--config", f"cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:  # the file is not a mapping, or not YAML/JSON
        raise UsageError("--config", str(exc).splitlines()[0][:300]) from None


def torch_threads(cfg: ServerConfig) -> tuple[int, str]:
    """The torch threads to run the model on, and where that number came from (for the start log)."""
    if cfg.threads:
        return cfg.threads, "--threads"
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env), "OMP_NUM_THREADS"
    cores = usable_cores()
    return model_threads(cores), f"{cores} usable cores"


def load_policy(cfg: ServerConfig):
    """The policy `cfg` names: a checkpoint, random weights of a preset, or the shipped checkpoint."""
    from palm.policy import PALMPolicy

    runtime = {"encoder_runtime": cfg.encoder_runtime, "encoder_cache": cfg.encoder_cache}
    if cfg.ckpt:
        policy = PALMPolicy.from_checkpoint(cfg.ckpt, device=cfg.device, dtype=cfg.dtype, confine=True,
                                            vision_weights=cfg.vision_weights, text_dir=cfg.text_dir, **runtime)
    elif cfg.random_init:
        policy = PALMPolicy.random_init(cfg.preset, device=cfg.device, dtype=cfg.dtype, seed=cfg.seed, **runtime)
    else:
        from palm.checkpoint import default_checkpoint_dir

        policy = PALMPolicy.from_checkpoint(default_checkpoint_dir(), device=cfg.device, dtype=cfg.dtype, **runtime)
    if cfg.noise_scale is not None:
        policy.set_noise_scale(cfg.noise_scale)
    if cfg.sample_draws is not None:
        policy.set_sample_draws(cfg.sample_draws)
    if cfg.compile:
        policy.compile_stages(cfg.compile_cache)  # compiled (or loaded) now, before the server binds its ports
    return policy


def main(argv: list[str] | None = None) -> int:
    return run_cli("palm-serve", serve, argv)


def serve(argv: list[str] | None = None) -> int:
    cfg = load_config(argv)
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    from palm_server.server import PolicyServer

    threads = None
    if cfg.device == "cpu":  # set before the model loads: the compiled stages' kernels are built for this count
        import torch

        threads, why = torch_threads(cfg)
        torch.set_num_threads(threads)
    try:
        policy = load_policy(cfg)
    except Exception as exc:  # noqa: BLE001 - a bad checkpoint is one line, never a traceback
        raise UsageError(None, flag_first(" ".join(str(exc).split())[:500] or type(exc).__name__)) from None
    if threads is not None:  # logged once the model has loaded: a bad checkpoint stays one line
        logging.getLogger("palm_server").info("event=threads torch=%d from=%s", threads, why)
    try:
        server = PolicyServer(policy, cfg)
    except (ValueError, OSError) as exc:  # a token file or key that cannot be read
        raise UsageError(None, flag_first(" ".join(str(exc).split())[:500])) from None
    stop = threading.Event()
    reload_auth = threading.Event()  # set by SIGHUP

    def on_signal(signum, _frame):
        logging.getLogger("palm_server").info("event=signal signal=%s", signal.Signals(signum).name)
        stop.set()

    drain = threading.Event()  # set by SIGUSR1; acted on by the loop below, not in the handler

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGUSR1, lambda signum, frame: drain.set())
    signal.signal(signal.SIGHUP, lambda signum, frame: reload_auth.set())
    try:
        server.start()
    except OSError as exc:  # a port in use: the message names the option
        raise UsageError(None, flag_first(str(exc))) from None
    print(f"{READY_PREFIX} " + " ".join(server.urls.values()), flush=True)
    while not stop.wait(0.2):
        if reload_auth.is_set():
            reload_auth.clear()
            logging.getLogger("palm_server").info("event=signal signal=SIGHUP (re-reading credentials)")
            server.reload_auth()
        if drain.is_set() and not server.core.draining:
            logging.getLogger("palm_server").info("event=signal signal=SIGUSR1")
            server.drain()
        if server.drained():
            logging.getLogger("palm_server").info("event=drained replica=%s", server.replica_id)
            break
    server.stop(grace=10.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
