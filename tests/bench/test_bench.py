"""palm-bench end to end: its own palm-serve subprocess, real loopback transports, a real policy.

No timing thresholds: the figures must exist, be finite and positive, and add up consistently.
"""

import math

import numpy as np
import pytest

from palm_client.bench.cli import build_parser, main
from palm_client.bench.runs import percentiles

FIGURES = ("p50", "p90", "p99", "max", "mean")


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def check_run(r: dict, steps: int) -> None:
    assert r["acts"] == steps * r["concurrency"], r["mode"]
    assert len(r["samples_ms"]) == r["acts"]
    assert all(_positive(r["latency_ms"][k]) for k in FIGURES), r["latency_ms"]
    lat = r["latency_ms"]
    assert lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert _positive(r["throughput_acts_s"]) and _positive(r["wall_s"])
    for stage in ("encode", "backbone", "sampling", "total"):
        assert _positive(r["server_ms"][stage]["p50"]), (r["mode"], stage)
    assert r["server_ms"]["queue"]["p50"] >= 0 and r["server_ms"]["decode"]["p50"] >= 0
    assert 1 <= r["batch_size_mean"] <= r["concurrency"]
    assert _positive(r["model_gflops_per_s"]) and _positive(r["matmul_fraction"])


def test_short_run_every_mode_structure(run_bench, tmp_path):
    plot = tmp_path / "bench.png"
    steps = 20
    res = run_bench(
        "--preset",
        "tiny",
        "--steps",
        str(steps),
        "--warmup",
        "2",
        "--concurrency",
        "1,8",
        "--modes",
        "inproc,grpc,zmq",
        "--threads",
        "1",
        "--plot",
        str(plot),
    )
    m = res["meta"]
    assert m["preset"] == "tiny" and m["threads"] == 1 and m["cameras"] == {"base": 128, "wrist": 128}
    assert len(m["load_avg_start"]) == 3 and m["server_startup_s"] > 0
    assert _positive(res["matmul_gflops"]["fp32"]) and _positive(res["matmul_gflops"]["bf16"])
    assert _positive(res["model"]["flops_per_act"])
    got = {(r["mode"], r["concurrency"]) for r in res["runs"]}
    assert got == {(mode, n) for mode in ("inproc", "grpc", "zmq") for n in (1, 8)}
    for r in res["runs"]:
        check_run(r, steps)
        if r["mode"] == "inproc":
            assert r["overhead_ms"]["p50"] == 0 and r["bytes"]["request"] == 0
        else:
            # two 128x128 RAW images are in every request; the answer is a small chunk
            assert r["bytes"]["request"] > 2 * 128 * 128 * 3 > r["bytes"]["response"] > 0
            # the client waits at least as long as the server works on the Act
            assert r["overhead_ms"]["p50"] > 0 and r["latency_ms"]["p50"] >= r["server_ms"]["total"]["p50"]
    # a server batches concurrent episodes: 8 episodes never all run alone
    zmq8 = next(r for r in res["runs"] if r["mode"] == "zmq" and r["concurrency"] == 8)
    assert zmq8["batch_size_mean"] > 1
    for name in ("zmq", "grpc", "zmq+think", "grpc+think", "grpc+think+hop", "grpc-aio+think+hop"):
        e = res["echo"][name]
        assert _positive(e["p50"]) and e["bytes"] > 2 * 128 * 128 * 3
    # the thinking echo is busy for the served step's p50 (grpc, the first served mode), excluded from its figures
    grpc1 = next(r for r in res["runs"] if r["mode"] == "grpc" and r["concurrency"] == 1)
    assert res["echo"]["zmq+think"]["think_ms"] == grpc1["server_ms"]["total"]["p50"]
    assert res["echo"]["zmq+think"]["p50"] < res["echo"]["zmq+think"]["think_ms"]
    names = {t["name"] for t in res["targets"]}
    assert {
        "zmq transport overhead p50, 1 episode",
        "grpc transport overhead p50, 1 episode",
        "tiny zmq: Acts/s at 8 episodes / at 1",
        "tiny zmq: p99 / p50 at 8 episodes",
        "zmq overhead / the zmq+think echo floor, 1 episode",
        "grpc overhead / the grpc+think echo floor, 1 episode",
    } <= names
    for t in res["targets"]:
        assert _positive(t["measured"]) and isinstance(t["met"], bool), t
    assert plot.stat().st_size > 10_000
    # the README tables come from the JSON: one row per run, the echo floors, one row per target
    from palm_client.bench.report import markdown

    md = markdown({"A": res})
    assert md.count("| A | tiny fp32 |") == len(res["runs"])
    assert "| A | " + " | ".join(f"{e['p50']:.2f}" for e in res["echo"].values()) + " |" in md
    assert sum(line.endswith(" |") and "| A: " in line for line in md.splitlines()) == len(res["targets"])


def test_inproc_variants_share_one_model(run_bench):
    """bf16 served, fp32 and uncached fp32 beside it: each its own policy over the same weights."""
    res = run_bench(
        "--preset",
        "tiny",
        "--dtype",
        "bf16",
        "--modes",
        "inproc",
        "--inproc-variants",
        "bf16,fp32,fp32-uncached",
        "--steps",
        "2",
        "--warmup",
        "1",
        "--threads",
        "1",
        "--no-echo",
    )
    runs = {r["mode"]: r for r in res["runs"]}
    assert set(runs) == {"inproc", "inproc-fp32", "inproc-fp32-uncached"}
    for r in runs.values():
        check_run(r, 2)
    # uncached re-encodes all 7 frames of the window every step
    assert runs["inproc-fp32-uncached"]["flops_per_act"] > 3 * runs["inproc-fp32"]["flops_per_act"]
    assert runs["inproc"]["flops_per_act"] == runs["inproc-fp32"]["flops_per_act"] == res["model"]["flops_per_act"]


def test_security_cost_beside_the_plain_transports(run_bench):
    """grpc-tls / zmq-curve: the same Acts against a second palm-serve with tokens, TLS and CURVE."""
    res = run_bench(
        "--preset",
        "tiny",
        "--modes",
        "grpc,grpc-tls,zmq,zmq-curve",
        "--steps",
        "4",
        "--warmup",
        "1",
        "--threads",
        "1",
        "--no-echo",
    )
    runs = {r["mode"]: r for r in res["runs"]}
    assert set(runs) == {"grpc", "grpc-tls", "zmq", "zmq-curve"}
    for r in runs.values():
        check_run(r, 4)
    assert runs["grpc-tls"]["bytes"] == runs["grpc"]["bytes"]
    costs = [t for t in res["targets"] if t["name"].startswith("cost of tokens")]
    assert len(costs) == 2 and all(math.isfinite(t["measured"]) for t in costs)


def test_spinning_client_beside_the_sleeping_one(run_bench):
    res = run_bench(
        "--preset",
        "tiny",
        "--modes",
        "zmq,zmq-spin",
        "--spin-us",
        "300",
        "--steps",
        "4",
        "--warmup",
        "2",
        "--threads",
        "1",
        "--no-echo",
    )
    runs = {r["mode"]: r for r in res["runs"]}
    assert set(runs) == {"zmq", "zmq-spin"}
    for r in runs.values():
        check_run(r, 4)
    assert runs["zmq-spin"]["bytes"] == runs["zmq"]["bytes"]


def test_against_a_running_server_jpeg(run_bench, policy):
    """--server: no server of its own, no torch needed on the bench side (no inproc, no FLOPs)."""
    from palm_server.testing import running_server

    with running_server(policy) as srv:
        res = run_bench(
            "--server",
            srv.urls["zmq"],
            "--server",
            srv.urls["grpc"],
            "--modes",
            "grpc,zmq",
            "--encoding",
            "jpeg",
            "--steps",
            "5",
            "--warmup",
            "1",
            "--no-echo",
        )
    assert {r["mode"] for r in res["runs"]} == {"grpc", "zmq"}
    assert "server_startup_s" not in res["meta"] and res["meta"]["encoding"] == "jpeg"
    for r in res["runs"]:
        assert r["acts"] == 5 and _positive(r["latency_ms"]["p50"]) and "model_gflops_per_s" not in r
        # JPEG of the synthetic frames is far smaller than the raw pixels
        assert 0 < r["bytes"]["request"] < 2 * 128 * 128 * 3 / 2
        assert _positive(r["server_ms"]["decode"]["p50"])
    assert any("no FLOP figures" in n for n in res["notes"])


def test_help_explains_every_figure(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for word in (
        "p50 p90 p99 max",
        "Acts/s",
        "queue decode encode backbone sampling",
        "batch",
        "overhead",
        "bytes",
        "GFLOP/s",
        "echo floors",
        "targets",
        "--concurrency",
        "--inproc-variants",
        "openpi",
    ):
        assert word in text, word


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--concurrency", "0"], "--concurrency"),
        (["--modes", "udp"], "--modes"),
        (["--inproc-variants", "fp8"], "--inproc-variants"),
    ],
)
def test_bad_arguments_name_the_flag(argv, field, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert field in capsys.readouterr().err


def test_missing_openpi_python_names_the_flag(tmp_path, capsys):
    assert main(["--modes", "openpi", "--openpi-python", str(tmp_path / "no-venv/bin/python")]) == 2
    assert "--openpi-python" in capsys.readouterr().err


def test_openpi_mode_without_venv_is_skipped_with_a_note(run_bench, monkeypatch):
    import palm_client.bench.cli as cli

    monkeypatch.setattr(cli, "find_openpi_python", lambda explicit: None)
    res = run_bench(
        "--preset", "tiny", "--modes", "openpi", "--steps", "2", "--warmup", "1", "--threads", "1", "--no-echo"
    )
    assert res["runs"] == [] and any("openpi: skipped" in n for n in res["notes"])
    assert "server_urls" not in res["meta"]  # no palm-serve started for a mode that cannot run


def test_percentiles_are_numpy_percentiles():
    x = np.arange(1, 101, dtype=float)
    p = percentiles(x)
    assert (
        p["p50"] == pytest.approx(50.5) and p["p99"] == pytest.approx(99.01) and p["max"] == 100 and p["mean"] == 50.5
    )
    assert all(math.isnan(v) for v in percentiles([]).values())


def test_grpc_aio_echo_answers_like_the_sync_one():
    """Both gRPC echoes give back the same bytes, thinking in the handler or on the worker thread."""
    from palm_client.bench.echo import grpc_echo
    from palm_client.bench.procs import start_echo

    echo, ports = start_echo()
    try:
        for port in (ports["grpc"], ports["grpc_aio"]):
            for hop in (False, True):
                times = grpc_echo(port, b"x" * 1000, 3, 1, think_ms=2.0, hop=hop)
                assert len(times) == 3 and all(math.isfinite(t) for t in times)
    finally:
        echo.close()


def test_paper_step_target_for_every_cached_variant():
    """Hand-made figures: each cached paper variant meets or misses the 150 ms target; uncached ones are not judged."""
    from palm_client.bench.report import targets

    def run(mode, p50):
        return {"mode": mode, "concurrency": 1, "latency_ms": {"p50": p50}}

    result = {
        "meta": {
            "preset": "paper",
            "device": "cpu",
            "ckpt": None,
            "dtype": "fp32",
            "encoder_runtime": "torch",
            "threads": 2,
            "encoding": "raw",
            "cameras": {"base": 224, "wrist": 224},
        },
        "runs": [run("inproc", 1300.0), run("inproc-int8-dynamic-onnx", 140.0), run("inproc-fp32-uncached", 5000.0)],
        "echo": {},
    }
    got = {t["name"]: t["met"] for t in targets(result)}
    assert got == {
        "paper cached fp32 step p50 (inproc)": False,
        "paper cached int8-dynamic-onnx step p50 (inproc)": True,
    }


def test_report_cli_needs_labelled_runs(capsys):
    from palm_client.bench.report import main as report_main

    assert report_main(["run.json"]) == 2
    assert "LABEL=RUN.json" in capsys.readouterr().err
