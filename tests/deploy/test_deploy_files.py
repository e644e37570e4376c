"""palm-envoy's configs and the deployment files, checked offline: Envoy's own validator, the
Kubernetes JSON schemas (kubernetes-validate ships them), and agreement between the files."""

import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from palm_server import envoy_front

ROOT = Path(__file__).resolve().parents[2]
K8S = ROOT / "docker" / "k8s"
K8S_VERSION = "1.33.0"


def _envoy():
    try:
        return envoy_front.envoy_binary()
    except FileNotFoundError as exc:
        pytest.skip(f"Envoy is not installed ({exc})")


def _validate(envoy: str, path: Path) -> None:
    r = subprocess.run([envoy, "--mode", "validate", "-c", str(path), "--log-level", "error"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]


def _regenerated(path: Path, tmp_path: Path) -> str:
    """Rerun the palm-envoy command written at the top of `path`, into a temporary file."""
    command = path.read_text().splitlines()[1].removeprefix("#   palm-envoy ")
    argv = shlex.split(command)
    out = argv.index("-o") + 1
    written, argv[out] = argv[out], str(tmp_path / "again.yaml")
    assert envoy_front.main(argv) == 0
    return (tmp_path / "again.yaml").read_text().replace(argv[out], written)


def _self_signed(tmp_path: Path) -> tuple[Path, Path]:
    if not shutil.which("openssl"):
        pytest.skip("openssl is not installed (needed to make a test certificate)")
    cert, key = tmp_path / "tls.crt", tmp_path / "tls.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=palm",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True, timeout=60)
    return cert, key


# ---------------------------------------------------------------- palm-envoy

def test_generated_config_passes_envoys_validator(tmp_path):
    envoy = _envoy()
    path = tmp_path / "envoy.yaml"
    assert envoy_front.main(["a=127.0.0.1:50051", "b=127.0.0.1:50052", "-o", str(path)]) == 0
    _validate(envoy, path)
    config = yaml.safe_load(path.read_text())
    assert config["admin"]["address"]["socket_address"]["address"] == "127.0.0.1"
    listener = config["static_resources"]["listeners"][0]
    assert listener["address"]["socket_address"] == {"address": "127.0.0.1", "port_value": 8080}
    clusters = {c["name"]: c for c in config["static_resources"]["clusters"]}
    assert set(clusters) == {"palm_any", "a", "b"}
    assert clusters["palm_any"]["lb_policy"] == "LEAST_REQUEST"
    assert clusters["palm_any"]["health_checks"][0]["grpc_health_check"]["service_name"] == "palm.v1.Placement"
    assert "outlier_detection" in clusters["palm_any"]
    routes = listener["filter_chains"][0]["filters"][0]["typed_config"]["route_config"]["virtual_hosts"][0]["routes"]
    assert routes[0]["match"] == {"path": "/palm.v1.PolicyService/Reset"}
    assert routes[0]["route"]["cluster"] == "palm_any" and "unavailable" in routes[0]["route"]["retry_policy"]["retry_on"]
    pinned = [r for r in routes if "cluster_header" in r["route"]]
    assert pinned[0]["route"]["cluster_header"] == envoy_front.REPLICA_HEADER


def test_placement_health_name_is_the_servers():
    from palm_server.grpc_transport import PLACEMENT_HEALTH_NAME

    assert envoy_front.PLACEMENT_HEALTH_NAME == PLACEMENT_HEALTH_NAME


def test_tls_front_passes_envoys_validator(tmp_path):
    envoy = _envoy()
    cert, key = _self_signed(tmp_path)
    path = tmp_path / "envoy.yaml"
    assert envoy_front.main(["a=palm-0.palm:50051", "--listen", "0.0.0.0:8443", "--tls-cert", str(cert),
                             "--tls-key", str(key), "--upstream-ca", str(cert), "-o", str(path)]) == 0
    _validate(envoy, path)
    assert yaml.safe_load(path.read_text())["static_resources"]["clusters"][1]["type"] == "STRICT_DNS"


@pytest.mark.parametrize("argv, message", [
    (["a=127.0.0.1:1", "--listen", "0.0.0.0:8080"], "beyond loopback"),
    (["a=127.0.0.1"], "NAME=HOST:PORT"),
    (["a.b=127.0.0.1:1"], "NAME=HOST:PORT"),
    (["a=127.0.0.1:1", "a=127.0.0.1:2"], "unique"),
    (["a=127.0.0.1:1", "--tls-cert", "c.pem"], "go together"),
])
def test_bad_arguments_are_one_line(argv, message, capsys):
    assert envoy_front.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


# ---------------------------------------------------------------- the files in docker/

@pytest.mark.parametrize("path", [ROOT / "docker" / "envoy.scale.yaml", K8S / "envoy-config.yaml"],
                         ids=["compose", "kubernetes"])
def test_committed_envoy_configs_are_what_palm_envoy_writes(path, tmp_path):
    assert path.read_text() == _regenerated(path, tmp_path), f"regenerate {path.name} with the command at its top"


def test_compose_envoy_config_passes_envoys_validator():
    _validate(_envoy(), ROOT / "docker" / "envoy.scale.yaml")


def test_compose_replicas_match_the_envoy_config():
    compose = yaml.safe_load((ROOT / "docker" / "compose.scale.yaml").read_text())
    envoy_cfg = yaml.safe_load((ROOT / "docker" / "envoy.scale.yaml").read_text())
    replicas = {name: s for name, s in compose["services"].items() if name.startswith("replica-")}
    assert len(replicas) >= 2
    for name, service in replicas.items():
        assert service["command"][service["command"].index("--replica-id") + 1] == name
        assert service["stop_signal"] == "SIGUSR1"
        assert all(p.startswith("127.0.0.1:") for p in service["ports"])
    clusters = {c["name"] for c in envoy_cfg["static_resources"]["clusters"]}
    assert clusters == {"palm_any", *replicas}
    assert compose["services"]["envoy"]["ports"] == ["127.0.0.1:8080:8080"]


def _k8s_docs():
    docs = []
    for name in ("palm-serve.yaml", "envoy.yaml"):
        docs += [d for d in yaml.safe_load_all((K8S / name).read_text()) if d]
    return docs


def test_kubernetes_manifests_match_the_official_schemas():
    kubernetes_validate = pytest.importorskip("kubernetes_validate", reason="pip install kubernetes-validate")
    docs = _k8s_docs()
    assert {d["kind"] for d in docs} == {"Service", "StatefulSet", "Deployment"}
    for doc in docs:
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)  # raises on any unknown or mistyped field


def test_the_schema_check_can_fail():
    kubernetes_validate = pytest.importorskip("kubernetes_validate", reason="pip install kubernetes-validate")
    sts = next(d for d in _k8s_docs() if d["kind"] == "StatefulSet")
    sts["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["periodSeconds"] = "twenty"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(sts, K8S_VERSION, strict=True)


def test_kubernetes_replicas_drain_and_are_the_envoy_clusters():
    docs = _k8s_docs()
    sts = next(d for d in docs if d["kind"] == "StatefulSet")
    service = next(d for d in docs if d["kind"] == "Service" and d["metadata"]["name"] == sts["spec"]["serviceName"])
    assert service["spec"]["clusterIP"] == "None" and service["spec"]["publishNotReadyAddresses"] is True
    pod = sts["spec"]["template"]["spec"]
    container = pod["containers"][0]
    assert container["args"][container["args"].index("--replica-id") + 1] == "$(POD_NAME)"
    assert "kill -USR1 1" in " ".join(container["lifecycle"]["preStop"]["exec"]["command"])
    probe = container["readinessProbe"]["exec"]["command"]
    assert probe[:4] == ["python", "-m", "palm_client", "grpc://127.0.0.1:50051"] and "--health" in probe
    args = container["args"]
    assert "--insecure" not in args and {"--auth-token-file", "--tls-cert", "--tls-key"} <= set(args)
    ttl = float(container["args"][container["args"].index("--episode-ttl-s") + 1])
    assert pod["terminationGracePeriodSeconds"] > ttl
    name = sts["metadata"]["name"]
    envoy_cfg = yaml.safe_load((K8S / "envoy-config.yaml").read_text())
    clusters = {c["name"]: c for c in envoy_cfg["static_resources"]["clusters"]}
    want = {f"{name}-{i}" for i in range(sts["spec"]["replicas"])}
    assert set(clusters) == {"palm_any", *want}
    for replica in want:
        address = clusters[replica]["load_assignment"]["endpoints"][0]["lb_endpoints"][0]["endpoint"]["address"]
        assert address["socket_address"]["address"] == f"{replica}.{service['metadata']['name']}"
    kustom = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert all((K8S / r).exists() for r in kustom["resources"])
    assert kustom["configMapGenerator"][0]["files"] == ["envoy.yaml=envoy-config.yaml"]
