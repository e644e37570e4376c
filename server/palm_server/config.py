"""The server's settings: one validated model shared by the CLI flags and the `--config` file."""

from __future__ import annotations

import ipaddress
import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from palm.config import MAX_MIN_SUBTASK_STEPS, MAX_PROGRESS_CONFIRM_ACTS, MAX_SAMPLE_DRAWS
from palm_client.contract import ENCODER_RUNTIMES, MAX_BATCH, MAX_INSTRUCTION_CHARS, SERVING_DTYPES


class ServerConfig(BaseModel):
    """Everything `palm-serve` can be told; a YAML/JSON `--config` file uses these field names."""

    model_config = ConfigDict(extra="forbid")

    # what to serve
    ckpt: str | None = Field(None, description="checkpoint directory (config.json + model.safetensors)")
    preset: Literal["tiny", "paper"] | None = Field(None, description="config preset, with random_init")
    random_init: bool = Field(False, description="serve random weights of `preset` (trying the service, benchmarks)")
    seed: int = Field(0, description="weight seed for random_init")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1 ...")
    dtype: Literal[SERVING_DTYPES] = Field("fp32", description="inference precision: fp32, bf16, int8 (int8 weights "
                                          "in the backbone and the DiT), int8-dynamic (fbgemm int8, x86 CPU); "
                                          "README \"Serving precision and the encoder runtime\"")
    encoder_runtime: Literal[ENCODER_RUNTIMES] = Field("torch", description="what runs the frozen ViT: torch, onnx "
                                                       "(exported once, ONNX Runtime on the CPU) or onnx-int8 (the "
                                                       "same with int8 matmul weights, activations quantized per "
                                                       "call); the onnx ones need palm-serving[onnx]")
    encoder_cache: str | None = Field(None, description="folder for the exported encoder of encoder_runtime onnx / onnx-int8; "
                                      "unset: ~/.cache/palm/encoder (README); at most PALM_CACHE_MAX_GB (default 4), "
                                      "the least recently used removed first")
    compile: bool = Field(False, description="run the DiT's denoising step and a keypoint CNN's frame encoder "
                          "compiled ahead of time (AOTInductor; fp32 and bf16): the tiny Act about 2x faster; the first start "
                          "compiles (a minute or two), later ones load the packages from compile_cache; README "
                          "\"Compiled stages\"")
    compile_cache: str | None = Field(None, description="folder for the compiled stages of compile; "
                                      "unset: ~/.cache/palm/compile (README); at most PALM_CACHE_MAX_GB (default 4), "
                                      "the least recently used removed first")
    vision_weights: str | None = Field(None, description="the official MAE file on this machine, for a checkpoint "
                                       "that records one (a checkpoint's own files must lie inside it)")
    text_dir: str | None = Field(None, description="the CLIP text model directory, for a checkpoint that records one")
    noise_scale: float | None = Field(None, ge=0, le=1, description="scale of the DiT's starting noise: 1 samples the "
                                      "learned action distribution, 0 starts every chunk from the prior's mean "
                                      "(deterministic); default: the checkpoint's dit.sample_noise_scale")
    sample_draws: int | None = Field(None, ge=1, le=MAX_SAMPLE_DRAWS, description="chunks sampled per Act; above 1 "
                                     "the medoid of the draws is served; default: the checkpoint's dit.sample_draws")
    threads: int | None = Field(None, ge=1, le=1024, description="torch threads of the model (default: "
                                "OMP_NUM_THREADS if set, else the usable cores, less one for the I/O threads "
                                "from 3 cores up)")
    # transports
    host: str = Field("127.0.0.1", description="address every transport binds")
    grpc_port: int = Field(50051, ge=-1, le=65535, description="gRPC port (0 = off, -1 = any free port)")
    zmq_port: int = Field(5555, ge=-1, le=65535, description="ZeroMQ ROUTER port (0 = off, -1 = any free port)")
    ws_port: int = Field(0, ge=-1, le=65535, description="openpi-compatible websocket port (0 = off, -1 = any free port)")
    metrics_port: int = Field(0, ge=-1, le=65535, description="Prometheus /metrics port (0 = off, -1 = any free port)")
    grpc_workers: int = Field(32, ge=1, description="gRPC handler threads (at most this many Acts wait at once)")
    max_message_bytes: int = Field(16 * 2**20, ge=1024, description="largest request accepted, in bytes")
    max_ws_connections: int = Field(32, ge=1, description="most open websocket connections (more are refused)")
    # security (README "Security")
    auth_token_file: str | None = Field(None, description="file of accepted tokens, one a line (one credential "
                                        "each); checked on every call, re-read on SIGHUP")
    tls_cert: str | None = Field(None, description="PEM certificate chain: gRPC and the websocket speak TLS")
    tls_key: str | None = Field(None, description="PEM private key of tls_cert")
    tls_client_ca: str | None = Field(None, description="PEM CA bundle: gRPC and the websocket require client "
                                      "certificates it signed (mutual TLS)")
    curve_secret_key: str | None = Field(None, description="ZeroMQ CURVE server key file (zmq.auth format, "
                                         "the .key_secret): ZeroMQ is encrypted and authenticated")
    curve_clients_dir: str | None = Field(None, description="directory of allowed ZeroMQ client public keys "
                                          "(.key files); re-read on SIGHUP")
    reflection: bool | None = Field(None, description="gRPC server reflection (default: on, off when "
                                    "auth_token_file is set)")
    insecure: bool = Field(False, description="allow a non-loopback host without encryption and tokens")
    max_episodes_per_credential: int | None = Field(
        None, ge=1, description="most open episodes of one credential (default: max_episodes)")
    max_inflight_per_credential: int | None = Field(
        None, ge=1, description="most Acts of one credential queued or running at once (default: max_queue)")
    # batching
    max_batch: int = Field(MAX_BATCH, ge=1, description="most requests in one model step")
    max_wait_ms: float = Field(2.0, ge=0, description="longest wait for more requests once one is queued")
    max_queue: int = Field(256, ge=1, description="most requests waiting for the model (more: RESOURCE_EXHAUSTED)")
    # episodes
    max_episodes: int = Field(64, ge=1, description="most open episodes")
    on_full: Literal["evict_lru", "reject"] = Field(
        "evict_lru", description="when max_episodes are open, a Reset evicts the least recently used idle "
        "episode (evict_lru) or fails with RESOURCE_EXHAUSTED (reject)")
    episode_ttl_s: float = Field(300.0, gt=0, description="an episode idle this long expires")
    max_instruction_chars: int = Field(MAX_INSTRUCTION_CHARS, ge=1, description="longest instruction accepted")
    max_subtasks: int = Field(32, ge=1, description="most subtask instructions in one Reset")
    # subtask tracking
    # (None: the checkpoint's own rule, its config's `switch`, chosen for that model in closed loop)
    progress_threshold: float | None = Field(None, ge=0, le=1, description="phi: progress that completes a subtask "
                                             "(default: the checkpoint's switch.progress_threshold)")
    min_subtask_steps: int | None = Field(None, ge=1, le=MAX_MIN_SUBTASK_STEPS, description="minimum dwell: Acts an episode spends in a "
                                          "subtask before it may advance (default: the checkpoint's switch.min_subtask_steps)")
    progress_confirm_acts: int | None = Field(None, ge=1, le=MAX_PROGRESS_CONFIRM_ACTS, description="consecutive Acts whose progress is >= phi "
                                              "that complete a subtask (default: the checkpoint's switch.progress_confirm_acts)")
    done_confirm_acts: int | None = Field(None, ge=1, le=MAX_PROGRESS_CONFIRM_ACTS, description="consecutive Acts whose progress is >= phi "
                                          "that complete the last subtask, which ends the episode (default: the checkpoint's "
                                          "switch.done_confirm_acts, else --progress-confirm-acts)")
    stall_acts: int | None = Field(None, ge=0, le=MAX_MIN_SUBTASK_STEPS, description="Acts in one subtask after which, "
                                   "until it completes, the DiT samples with --stall-noise-scale; 0: off (default: the "
                                   "checkpoint's switch.stall_acts)")
    stall_noise_scale: float | None = Field(None, ge=0, le=1, description="the sampling noise of a subtask that has run "
                                            "--stall-acts Acts without completing (default: the checkpoint's "
                                            "switch.stall_noise_scale)")
    # running as one replica of many
    replica_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_:-]{1,64}$", description="this replica's name, "
                                   "the prefix of the episode ids it makes (default: host name and port)")
    # logging
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log verbosity")

    @model_validator(mode="after")
    def _check(self) -> "ServerConfig":
        if self.ckpt and self.random_init:
            raise ValueError("random_init: cannot be combined with ckpt (serve one or the other)")
        if self.random_init and not self.preset:
            raise ValueError("preset: random_init needs a preset, tiny or paper")
        if self.preset and not self.random_init:
            raise ValueError(f"random_init: --preset {self.preset} needs --random-init "
                             "(or serve a checkpoint with --ckpt DIR)")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("tls_key: --tls-cert and --tls-key go together")
        if self.tls_client_ca and not self.tls_cert:
            raise ValueError("tls_client_ca: mutual TLS needs --tls-cert and --tls-key too")
        if self.curve_clients_dir and not self.curve_secret_key:
            raise ValueError("curve_clients_dir: needs --curve-secret-key (the server's CURVE key)")
        if not self.insecure:
            gaps = self.exposure_gaps()
            if gaps:
                raise ValueError(f"host: {self.host} is not loopback, but {'; '.join(gaps)}. Turn them on "
                                 "(README \"Security\") or pass --insecure to serve unprotected anyway")
        return self

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def exposure_gaps(self) -> list[str]:
        """What is unprotected on a non-loopback host (empty on loopback, or when all is protected)."""
        if self.loopback:
            return []
        gaps = []
        if not self.auth_token_file:
            gaps.append("no --auth-token-file")
        if (self.grpc_port or self.ws_port) and not self.tls_cert:
            gaps.append("gRPC/websocket without TLS (--tls-cert/--tls-key)")
        if self.zmq_port and not self.curve_secret_key:
            gaps.append("ZeroMQ without CURVE (--curve-secret-key)")
        return gaps

    @property
    def reflection_on(self) -> bool:
        return self.reflection if self.reflection is not None else not self.auth_token_file

    @classmethod
    def from_file(cls, path: str | Path, **overrides) -> "ServerConfig":
        """Read a YAML or JSON file of these fields; `overrides` (e.g. CLI flags) win."""
        text = Path(path).read_text()
        if str(path).endswith(".json"):
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of ServerConfig fields, got {type(data).__name__}")
        data = {k.replace("-", "_"): v for k, v in data.items()}
        data.update(overrides)
        return cls(**data)
