"""palm-serve as a user runs it: --help, config files, the bare command, SIGTERM during an Act."""

import json
import signal
import subprocess
import sys
import threading
import time

import pytest
from palm_client.usage import UsageError

from palm_client import PolicyClient, errors
from palm_server import ServerConfig
from palm_server.cli import build_parser, load_config
from palm_client.serve_process import ServeProcess


def test_help_reads_like_documentation():
    text = " ".join(build_parser().format_help().split())
    for needle in ("--ckpt DIR", "--preset {tiny,paper}", "--random-init", "--grpc-port PORT", "--zmq-port PORT",
                   "--max-batch N", "--max-wait-ms MS", "--progress-threshold PHI", "--max-episodes N",
                   "--episode-ttl-s S", "--metrics-port PORT", "--config FILE", "--ws-port PORT",
                   "(default: 32)", "(default: the checkpoint's switch.progress_threshold)", "(default: 50051)",
                   "(default: 127.0.0.1)", "SIGTERM"):
        assert needle in text, needle


def test_config_file_and_flags(tmp_path):
    yaml_file = tmp_path / "serve.yaml"
    yaml_file.write_text("preset: tiny\nrandom-init: true\nmax_batch: 4\nprogress_threshold: 0.8\n")
    cfg = load_config(["--config", str(yaml_file), "--max-batch", "16"])
    assert (cfg.preset, cfg.random_init, cfg.max_batch, cfg.progress_threshold) == ("tiny", True, 16, 0.8)
    json_file = tmp_path / "serve.json"
    json_file.write_text(json.dumps({"zmq_port": 0, "episode_ttl_s": 5}))
    cfg = load_config(["--config", str(json_file)])
    assert cfg.zmq_port == 0 and cfg.episode_ttl_s == 5 and cfg.grpc_port == 50051
    bad = tmp_path / "bad.yaml"
    bad.write_text("max_bacth: 4\n")
    with pytest.raises(Exception, match="max_bacth"):
        load_config(["--config", str(bad)])


def test_switch_flags_accept_what_a_checkpoint_switch_rule_accepts():
    """palm-serve's switch flags override the checkpoint's `switch`: both take the same bounds (palm.config)."""
    from palm.config import SwitchConfig

    for field in ("progress_threshold", "progress_confirm_acts", "min_subtask_steps"):
        served, carried = ServerConfig.model_fields[field], SwitchConfig.model_fields[field]
        assert served.metadata == carried.metadata, field
    with pytest.raises(Exception, match="min_subtask_steps"):
        ServerConfig(preset="tiny", random_init=True, min_subtask_steps=1001)
    with pytest.raises(Exception, match="min_subtask_steps"):
        SwitchConfig(min_subtask_steps=1001)


def _run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "palm_server.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_bad_flags_name_the_field():
    r = _run_cli("--progress-threshold", "1.5", "--preset", "tiny", "--random-init")
    assert r.returncode == 2 and r.stderr.startswith("palm-serve: --progress-threshold: ")
    r = _run_cli("--preset", "tiny")
    assert r.returncode == 2 and "--random-init" in r.stderr


def test_bare_palm_serve_serves_the_default_checkpoint_or_says_how():
    from palm.checkpoint import default_checkpoint_dir

    try:
        default_checkpoint_dir()
    except FileNotFoundError:
        r = _run_cli("--grpc-port", "0", "--zmq-port", "0")
        assert r.returncode == 2
        assert "--preset tiny --random-init" in r.stderr and "--ckpt DIR" in r.stderr
    else:
        from palm.checkpoint import weights_hash

        with ServeProcess([], env={"OMP_NUM_THREADS": "1"}) as srv:
            with PolicyClient.connect(srv.url) as client:
                assert client.metadata["checkpoint_hash"] == weights_hash(default_checkpoint_dir())
                assert [c["name"] for c in client.metadata["cameras"]] == ["base", "wrist"]


def test_palm_serve_quickstart_and_sigterm_finishes_the_act_in_flight(make_obs):
    with ServeProcess(["--preset", "tiny", "--random-init", "--max-wait-ms", "2000"],
                      env={"OMP_NUM_THREADS": "1"}) as srv:
        assert srv.ready_line.startswith("palm-serve: serving grpc://127.0.0.1:") and set(srv.urls) == {"grpc", "zmq"}
        client = PolicyClient.connect(srv.urls["zmq"], timeout_s=20.0)
        assert client.health() == "SERVING"  # the ready line comes after the warm-up
        ep = client.reset("put the pineapple on the white plate")
        client.reset("a second open episode makes the batcher wait max_wait_ms")
        box = {}
        t = threading.Thread(target=lambda: box.update(r=ep.act(*make_obs(0))))
        t.start()
        time.sleep(1.0)  # the Act now waits in the batcher (max_wait_ms 2000, two episodes open)
        srv.proc.send_signal(signal.SIGTERM)
        t.join(30)
        assert box["r"].actions.shape == (3, 7)  # answered, not dropped
        assert srv.proc.wait(30) == 0
        log = srv.output()
        assert "event=signal signal=SIGTERM" in log and "event=stopped" in log
        assert "event=threads torch=1 from=OMP_NUM_THREADS" in log
        assert f"event=act episode={ep.episode_id} seq=0" in log
        with pytest.raises(errors.DeadlineExceeded):
            PolicyClient(srv.urls["zmq"], timeout_s=0.3).health()


@pytest.mark.parametrize("field", ["grpc_port", "zmq_port", "ws_port"])
def test_a_port_in_use_is_named(policy, field):
    import socket

    from palm_server import PolicyServer, ServerConfig

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        ports = {"grpc_port": 0, "zmq_port": 0, "ws_port": 0, field: busy.getsockname()[1]}
        with pytest.raises(OSError, match=f"{field}: could not listen on 127.0.0.1:{ports[field]}"):
            PolicyServer(policy, ServerConfig(log_level="warning", **ports)).start()


def _placement_health(port: int) -> str:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from palm_server.grpc_transport import PLACEMENT_HEALTH_NAME

    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=PLACEMENT_HEALTH_NAME), timeout=5)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def test_sigusr1_drains_then_exits_0_when_the_last_episode_ends(make_obs):
    with ServeProcess(["--preset", "tiny", "--random-init", "--zmq-port", "0", "--replica-id", "r7"],
                      env={"OMP_NUM_THREADS": "1"}) as srv:
        grpc_port = int(srv.url.rsplit(":", 1)[1])
        client = PolicyClient.connect(srv.url)
        assert client.health() == "SERVING"
        assert _placement_health(grpc_port) == "SERVING"
        ep = client.reset("put the pineapple on the white plate")
        assert ep.episode_id.startswith("r7.")
        srv.proc.send_signal(signal.SIGUSR1)
        end = time.monotonic() + 10
        while _placement_health(grpc_port) != "NOT_SERVING":
            assert time.monotonic() < end
            time.sleep(0.1)
        with pytest.raises(errors.Unavailable, match="draining"):
            client.reset("a new episode goes elsewhere")
        assert client.health() == "SERVING"  # the open episode is still served
        assert ep.act(*make_obs(0)).actions.shape == (3, 7)
        assert srv.proc.poll() is None
        ep.end()
        assert srv.proc.wait(30) == 0
        log = srv.output()
        assert "event=drain replica=r7 open=1" in log and "event=drained replica=r7" in log


def test_noise_scale_flag_reaches_the_served_policy():
    from palm_server.cli import load_policy

    served = ["--preset", "tiny", "--random-init"]
    assert load_policy(load_config(served)).cfg.dit.sample_noise_scale == 1.0
    assert load_policy(load_config([*served, "--noise-scale", "0"])).cfg.dit.sample_noise_scale == 0.0
    with pytest.raises(UsageError, match="--noise-scale: input should be less than or equal to 1, got 1.5"):
        load_config(["--noise-scale", "1.5"])
    assert load_policy(load_config([*served, "--sample-draws", "4"])).cfg.dit.sample_draws == 4
    with pytest.raises(UsageError, match="--sample-draws: input should be greater than or equal to 1, got 0"):
        load_config(["--sample-draws", "0"])


def test_compile_flag_reaches_the_served_policy():
    """--compile reaches PALMPolicy.compile_stages (its outputs and compiles: tests/bench/test_fast_paths.py):
    off by default, and an int8 precision refuses it naming the option."""
    from palm_server.cli import load_policy

    assert load_config([]).compile is False
    assert load_config(["--compile"]).compile is True
    assert load_config(["--compile-cache", "/tmp/x"]).compile_cache == "/tmp/x"
    with pytest.raises(ValueError, match="compile: runs with dtype fp32 or bf16, got 'int8'"):
        load_policy(load_config(["--preset", "tiny", "--random-init", "--compile", "--dtype", "int8"]))
