# palm-serve on CPU.   docker build -f docker/Dockerfile -t palm-serve:cpu .
#                      docker run --rm -p 127.0.0.1:50051:50051 -p 127.0.0.1:5555:5555 palm-serve:cpu --preset tiny --random-init --insecure
#   (--insecure: loopback-published trial only; the secure way is docker/compose.yaml)
FROM python:3.11-slim

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# 1: g++ too (about 200 MB), which palm-serve --compile needs at its first start to build the compiled stages
ARG WITH_COMPILER=0
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1

# OpenCV and MuJoCo's offscreen renderer need these shared libraries
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libegl1 libglib2.0-0 \
    && if [ "${WITH_COMPILER}" = 1 ]; then apt-get install -y --no-install-recommends g++; fi \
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

# healthy = the gRPC health service says SERVING (only after the model has warmed up). With TLS on,
# set PALM_HEALTH_ARGS="--tls-ca /secrets/ca.pem --tls-server-name NAME" (+ --tls-cert/--tls-key for mTLS).
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD python -m palm_client grpc://127.0.0.1:50051 --health $PALM_HEALTH_ARGS

# 0.0.0.0 inside the container (so published ports reach it): palm-serve then refuses to start
# unprotected. Pass the secure options (README "Security", docker/compose.yaml) or, for a trial
# published on the host's loopback only, --insecure.
ENTRYPOINT ["palm-serve", "--host", "0.0.0.0"]
CMD []
