# palm-serve on CPU.   docker build -f docker/Dockerfile -t palm-serve:cpu .
#                      docker run --rm -p 50051:50051 -p 5555:5555 palm-serve:cpu --preset tiny --random-init
FROM python:3.11-slim

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1

# OpenCV and MuJoCo's offscreen renderer need these shared libraries
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libegl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

# torch first, from the CPU wheel index, so the project's install finds it satisfied
RUN pip install torch==2.13.0 --index-url "${TORCH_INDEX}"

WORKDIR /opt/palm
COPY pyproject.toml README.md ./
COPY palm ./palm
COPY server ./server
COPY client ./client
COPY protos ./protos
RUN pip install . && useradd --create-home --uid 1000 palm
USER 1000:1000
EXPOSE 50051 5555 9090

# healthy = the gRPC health service says SERVING (only after the model has warmed up)
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import grpc,sys; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; s=g.HealthStub(grpc.insecure_channel('127.0.0.1:50051')).Check(h.HealthCheckRequest(), timeout=4).status; sys.exit(0 if s == h.HealthCheckResponse.SERVING else 1)"]

ENTRYPOINT ["palm-serve", "--host", "0.0.0.0"]
CMD []
