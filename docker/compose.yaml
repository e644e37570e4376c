# The server beside a client container that runs one episode against it once it is healthy, the
# secure way (README "Security"): tokens, TLS and CURVE, from files mounted read-only, and every port
# published on the host's loopback unless PALM_PUBLISH says otherwise.
#
#   docker/secrets/server/  tokens, server.pem + server.key (a certificate whose names include
#                           "server", the compose service name), ca.pem, server.key_secret (CURVE),
#                           curve_clients/ (the allowed clients' CURVE public keys)
#   docker/secrets/client/  ca.pem and token (one line: a token from the server's tokens file)
#   (the README "Security" commands make these; the client never sees the server's keys)
#
#   docker compose -f docker/compose.yaml up --build
#   PALM_PUBLISH=0.0.0.0 docker compose -f docker/compose.yaml up   # reachable beyond this machine
#
# For a GPU, set the server's build to Dockerfile.cuda and add under it:
#   deploy: {resources: {reservations: {devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]}}}
services:
  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: palm-serve:cpu
    command: ["--preset", "tiny", "--random-init",
              "--auth-token-file", "/secrets/tokens",
              "--tls-cert", "/secrets/server.pem", "--tls-key", "/secrets/server.key",
              "--curve-secret-key", "/secrets/server.key_secret", "--curve-clients-dir", "/secrets/curve_clients",
              "--metrics-port", "9090"]
    volumes:
      - ./secrets/server:/secrets:ro
    environment:
      PALM_HEALTH_ARGS: "--tls-ca /secrets/ca.pem --tls-server-name server"
    ports:
      - "${PALM_PUBLISH:-127.0.0.1}:50051:50051"
      - "${PALM_PUBLISH:-127.0.0.1}:5555:5555"
      - "127.0.0.1:9090:9090"   # Prometheus metrics carry no credentials: this machine only
    stop_signal: SIGTERM        # NOT_SERVING, UNAVAILABLE for new calls, the accepted ones finish
    stop_grace_period: 15s      # `docker compose kill -s HUP server` re-reads tokens and CURVE keys

  client:
    build:
      context: ..
      dockerfile: docker/Dockerfile.client
    image: palm-client
    command: ["grpc://server:50051", "--steps", "20", "--token-file", "/secrets/token", "--tls-ca", "/secrets/ca.pem"]
    volumes:
      - ./secrets/client:/secrets:ro
    depends_on:
      server:
        condition: service_healthy
