"""palm_client is torch-free: importing it and running an episode never loads torch (or palm)."""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CLIENT = ROOT / "client" / "palm_client"
MINE = [p for p in CLIENT.rglob("*.py") if not {"harness", "bench"} & set(p.relative_to(CLIENT).parts)]
ALLOWED = {"numpy", "grpc", "google", "zmq", "msgpack", "cv2", "palm_client"}

EPISODE = r"""
import sys
import numpy as np
import palm_client
from palm_client import ChunkExecutor, PolicyClient
for url in sys.argv[1:]:
    client = PolicyClient.connect(url, encoding="jpeg")
    assert client.health() == "SERVING"
    ep = client.reset("put the pineapple on the white plate", seed=1)
    ex = ChunkExecutor(ep)
    for _ in range(4):
        ex.step({"base": np.zeros((64, 64, 3), np.uint8), "wrist": np.zeros((64, 64, 3), np.uint8)}, np.zeros(7))
    ep.end()
    client.close()
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "palm", "palm_server", "transformers"))
print("FORBIDDEN", bad)
assert not bad, bad
"""


@pytest.fixture(scope="module")
def server():
    import torch

    torch.set_num_threads(1)
    from palm.policy import PALMPolicy
    from palm_server.testing import running_server

    with running_server(PALMPolicy.random_init("tiny", seed=0)) as srv:
        yield srv


def test_an_episode_over_both_transports_never_imports_torch(server):
    r = subprocess.run([sys.executable, "-c", EPISODE, server.urls["grpc"], server.urls["zmq"]],
                       capture_output=True, text=True, timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "FORBIDDEN []" in r.stdout



def _stdlib():
    return set(sys.stdlib_module_names)


def test_client_modules_import_only_stdlib_and_declared_dependencies():
    stdlib = _stdlib()
    for path in MINE:
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                assert top in stdlib or top in ALLOWED, f"{path.relative_to(ROOT)} imports {name}"


def test_client_pyproject_declares_exactly_the_light_dependencies():
    meta = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("=")[0].split("<")[0].strip() for d in meta["dependencies"]}
    assert names == {"numpy", "grpcio", "protobuf", "pyzmq", "msgpack", "opencv-python-headless"}


def test_generated_stubs_import_as_palm_client_proto():
    text = (CLIENT / "proto" / "palm" / "v1" / "policy_pb2_grpc.py").read_text()
    assert "from palm_client.proto.palm.v1 import policy_pb2" in text
    assert "\nfrom palm.v1" not in text and "\nimport palm" not in text
    from palm_client.proto.palm.v1 import policy_pb2

    assert policy_pb2.DESCRIPTOR.package == "palm.v1"
    assert set(policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].methods_by_name) == {
        "GetMetadata", "Reset", "Act", "EndEpisode", "GetLoad", "ExportEpisode", "ImportEpisode"}


def test_no_client_module_imports_palm_torch_or_the_server_not_even_lazily():
    """The layers point one way (DESIGN.md): every module of palm_client, harnesses and bench
    included, imports neither palm, torch nor palm_server, at the top or inside a function."""
    found = []
    for path in CLIENT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                      if n.split(".")[0] in ("palm", "torch", "palm_server")]
    assert not found, found
