# Two palm-serve replicas behind one Envoy (README "Scaling out").
#   docker compose -f docker/compose.scale.yaml up --build
# Clients: grpc://127.0.0.1:8080 (Envoy, one address for every episode), or the palm_client pool over
# the replicas themselves: "grpc://127.0.0.1:50061,127.0.0.1:50062" or "zmq://127.0.0.1:5561,127.0.0.1:5562"
# (ZeroMQ has no L7 proxy). Every port is published on the host's loopback only.
# More replicas: add a service like replica-1 (its own --replica-id and ports) and regenerate
# docker/envoy.scale.yaml with the palm-envoy command written at its top.
# Drain one replica: docker compose -f docker/compose.scale.yaml stop replica-1 (SIGUSR1: no new
# episodes, the open ones are served until they end or expire, then it exits 0).
x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: palm-serve:cpu
  stop_signal: SIGUSR1
  stop_grace_period: 330s   # --episode-ttl-s 300: the longest an idle open episode can hold a drain

services:
  replica-0:
    <<: *replica
    # --insecure: the replicas bind 0.0.0.0 inside their containers, published on the host's loopback
    # only; beyond one machine give them tokens and TLS (README "Security")
    command: ["--preset", "tiny", "--random-init", "--replica-id", "replica-0", "--insecure"]
    ports: ["127.0.0.1:50061:50051", "127.0.0.1:5561:5555"]

  replica-1:
    <<: *replica
    command: ["--preset", "tiny", "--random-init", "--replica-id", "replica-1", "--insecure"]
    ports: ["127.0.0.1:50062:50051", "127.0.0.1:5562:5555"]

  envoy:
    image: envoyproxy/envoy:v1.40-latest
    command: ["-c", "/etc/palm-envoy/envoy.yaml", "--concurrency", "2", "--log-level", "warning"]
    volumes: ["./envoy.scale.yaml:/etc/palm-envoy/envoy.yaml:ro"]
    ports: ["127.0.0.1:8080:8080"]
    depends_on:
      replica-0: {condition: service_healthy}
      replica-1: {condition: service_healthy}
