"""The README's Python examples run as written (against a server on a free port)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def _python_blocks(section: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", section, re.S)


@pytest.fixture(scope="module")
def server():
    import torch

    torch.set_num_threads(1)
    from palm.policy import PALMPolicy
    from palm_server.testing import running_server

    with running_server(PALMPolicy.random_init("tiny", seed=0), ws_port=0) as srv:
        yield srv


def _run(code: str, server) -> str:
    code = code.replace("127.0.0.1:50051", f"127.0.0.1:{server.grpc_port}")
    code = code.replace("127.0.0.1:5555", f"127.0.0.1:{server.zmq_port}")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_quickstart_commands_are_the_real_ones():
    section = _section("Quickstart")
    assert "palm-serve --preset tiny --random-init" in section and "bash scripts/test" in section
    assert 'pip install -e ".[dev]"' in section
    example = _python_blocks(section)[0]
    assert len(example.strip().splitlines()) <= 14


def test_quickstart_python_example_runs_an_episode(server):
    out = _run(_python_blocks(_section("Quickstart"))[0], server).strip().splitlines()
    assert len(out) == 20 and out[0].startswith("0 [") and out[-1].startswith("19 [") and out[-1].endswith(" ms")


def test_zmq_wire_format_example_runs_with_only_pyzmq_and_msgpack(server):
    code = _python_blocks(_section("ZeroMQ wire format"))[0]
    assert "RCVTIMEO" in code  # without a server the example ends instead of hanging
    _run(code + "\nassert actions.shape == (3, 7)\nimport sys\n"
         "assert not {'palm_client', 'grpc', 'torch'} & set(sys.modules)\n", server)
