"""Every CLI answers a user's mistake in one line, `palm-X: --flag: what was wrong ...`, exit 2.

Each case runs the CLI's real `main` in this process (bad type, bad choice, unknown flag, a value
out of range, a missing or wrong file, a server that is not there) and reads stderr."""

from __future__ import annotations

import importlib

import pytest

from palm_client.serve_process import free_port

NOBODY = f"grpc://127.0.0.1:{free_port()}"

CASES = [
    # (entry point, argv, the line starts with)
    (
        "palm_server.cli",
        ["--grpc-port", "99999"],
        "palm-serve: --grpc-port: input should be less than or equal to 65535",
    ),
    ("palm_server.cli", ["--grpc-port", "x"], "palm-serve: --grpc-port: invalid int value: 'x'"),
    ("palm_server.cli", ["--preset", "tiny"], "palm-serve: --random-init: --preset tiny needs --random-init"),
    ("palm_server.cli", ["--dtype", "fp8"], "palm-serve: --dtype: invalid choice: 'fp8'"),
    ("palm_server.cli", ["--bogus"], "palm-serve: --bogus: unknown option"),
    (
        "palm_server.cli",
        ["--config", "/nonexistent/serve.yaml"],
        "palm-serve: --config: cannot read /nonexistent/serve.yaml",
    ),
    ("palm_server.cli", ["--ckpt", "{tmp}"], "palm-serve: --ckpt: {tmp} is not a PALM checkpoint"),
    ("palm.eval.sim_cli", ["--server", "127.0.0.1:50051"], "palm-sim: --server: url: expected grpc://HOST:PORT"),
    (
        "palm.eval.sim_cli",
        ["--server", NOBODY, "--timeout", "0.2"],
        f"palm-sim: --server: no policy server answered at {NOBODY}",
    ),
    ("palm.eval.sim_cli", ["--episodes", "0"], "palm-sim: --episodes: expected >= 1, got 0"),
    (
        "palm.eval.sim_cli",
        ["--perturb", "quake"],
        "palm-sim: --perturb: kind must be one of relocate, lighting, distractors",
    ),
    ("palm.eval.sim_cli", ["--encoding", "webp"], "palm-sim: --encoding: expected one of raw, jpeg, png, got 'webp'"),
    (
        "palm.eval.cli",
        ["--ckpt", "{tmp}", "--out", "{tmp}/ev"],
        "palm-eval: palm-serve: --ckpt: {tmp} is not a PALM checkpoint",
    ),
    ("palm.eval.cli", ["--episodes", "1"], "palm-eval: give exactly one of --server URL, --ckpt DIR"),
    ("palm.eval.cli", ["--random-init"], "palm-eval: --random-init: needs a model size: add --preset tiny"),
    ("palm.eval.cli", ["--policy", "expert", "--workers", "-1"], "palm-eval: --workers: expected >= 1, got -1"),
    (
        "palm.eval.cli",
        ["--server", NOBODY, "--perturb", "relocate@soon"],
        "palm-eval: --perturb: expected KIND, KIND@STEP",
    ),
    ("palm.eval.demo", ["--preset", "tiny"], "palm-demo: --preset: tiny needs --random-init"),
    ("palm.eval.demo", ["--episodes", "x"], "palm-demo: --episodes: expected an integer >= 1, got 'x'"),
    ("palm_client.bench.cli", ["--steps", "0"], "palm-bench: --steps: expected >= 1, got 0"),
    (
        "palm_client.bench.cli",
        ["--server", "http://x:1"],
        "palm-bench: --server: expected grpc://, zmq:// or ws:// URLs",
    ),
    (
        "palm_client.bench.cli",
        ["--modes", "grpc,carrier-pigeon"],
        "palm-bench: --modes: expected a comma-separated subset",
    ),
    (
        "palm.train.cli",
        ["policy"],
        "palm-train: data: required, not given; set it in the --config file or as FIELD=VALUE",
    ),
    ("palm.train.cli", ["policy", "data=x", "steps=-1"], "palm-train: steps: input should be greater than 0, got -1"),
    ("palm.train.cli", ["policy", "--config", "/nonexistent/train.yaml"], "palm-train: --config:"),
    ("palm.train.cli", ["fly"], "palm-train: command: invalid choice: 'fly'"),
    (
        "palm.data.collect",
        ["--episodes", "1", "--out", "{tmp}"],
        "palm-collect: --out: {tmp}/dataset.json: a dataset is already there",
    ),
    ("palm.data.collect", ["--out", "{tmp}/new"], "palm-collect: --episodes: required, not given"),
    (
        "palm.data.collect",
        ["--episodes", "1", "--out", "{tmp}/new", "--variant", "chain9"],
        "palm-collect: --variant: expected names from",
    ),
    ("palm_client.harness.xarm_driver", ["--max-steps", "0"], "palm-xarm: --max-steps: expected >= 1, got 0"),
    (
        "palm_client.harness.xarm_driver",
        ["--server", NOBODY, "--instruction", "x"],
        "palm-xarm: --config: required, not given",
    ),
    (
        "palm_client.harness.xarm_driver",
        ["--server", NOBODY, "--instruction", "x", "--config", "/nonexistent.yaml"],
        "palm-xarm: --config: no such file '/nonexistent.yaml'",
    ),
    (
        "palm_client.harness.libero_harness",
        ["--workers", "0", "--server", NOBODY],
        "palm-libero: --workers: expected >= 1, got 0",
    ),
]


@pytest.mark.parametrize(
    "module, argv, expected", CASES, ids=[f"{m.split('.')[-1]}:{' '.join(a)[:40]}" for m, a, _ in CASES]
)
def test_a_mistake_is_one_line_and_exit_2(module, argv, expected, tmp_path, capsys):
    (tmp_path / "dataset.json").write_text("{}")  # a folder that holds a dataset, and is not a checkpoint
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    expected = expected.replace("{tmp}", str(tmp_path))
    main = importlib.import_module(module).main
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors exit from parse_args
        rc = exc.code
    err = capsys.readouterr().err
    lines = [
        ln
        for ln in err.splitlines()
        if ln.strip() and "waiting for the server" not in ln and "starting palm-serve" not in ln
    ]
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(expected), lines[0]


def test_the_wrong_scheme_is_named_and_the_wait_is_honoured(capsys):
    """grpc:// on a ZeroMQ port says so; a ZeroMQ wait of 1 s ends after about 1 s (not after the
    10 s call timeout)."""
    import time

    import zmq

    from palm.eval import sim_cli

    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    try:
        assert sim_cli.main(["--server", f"grpc://127.0.0.1:{port}", "--timeout", "0"]) == 2
        assert f"this looks like a ZeroMQ endpoint; use zmq://127.0.0.1:{port}" in capsys.readouterr().err
        t0 = time.monotonic()
        assert sim_cli.main(["--server", f"zmq://127.0.0.1:{free_port()}", "--timeout", "1"]) == 2
        assert time.monotonic() - t0 < 4.0
        assert "no policy server answered" in capsys.readouterr().err
    finally:
        router.close(0)
        ctx.term()


def test_no_gl_backend_is_one_line_naming_the_packages(monkeypatch, tmp_path, capsys):
    """No OpenGL for offscreen rendering: palm-sim names the packages and the MUJOCO_GL choices."""
    from palm.eval import sim_cli
    from palm.sim import render

    def no_gl():
        raise RuntimeError("Cannot initialize a EGL device display. This likely means that your EGL driver ...")

    monkeypatch.setattr(render, "_gl_context_class", no_gl)
    rc = sim_cli.main(["--policy", "expert", "--max-steps", "2", "--record", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("palm-sim: MUJOCO_GL=egl: cannot render offscreen (RuntimeError: Cannot initialize")
    assert "apt-get install libegl1 libgl1" in err[0] and "osmesa" in err[0] and "glfw" in err[0]
    monkeypatch.undo()
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    assert sim_cli.main(["--policy", "expert", "--max-steps", "2", "--record", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("palm-sim: MUJOCO_GL: expected egl, osmesa or glfw, got 'vulkan'")
