# The server beside a client container that runs one episode against it once it is healthy.
#   docker compose -f docker/compose.yaml up --build
# For a GPU, set the server's build to Dockerfile.cuda and add under it:
#   deploy: {resources: {reservations: {devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]}}}
services:
  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: palm-serve:cpu
    command: ["--preset", "tiny", "--random-init", "--metrics-port", "9090"]
    ports:
      - "50051:50051"
      - "5555:5555"
      - "9090:9090"
    stop_signal: SIGTERM
    stop_grace_period: 15s

  client:
    build:
      context: ..
      dockerfile: docker/Dockerfile.client
    image: palm-client
    command: ["grpc://server:50051", "--steps", "20"]
    depends_on:
      server:
        condition: service_healthy
