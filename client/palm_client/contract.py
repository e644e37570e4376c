"""The numbers both sides of the wire agree on (docs/contracts.md), in one torch-free module.

The client, the simulator, the evaluator, the model config and the server all read these, so a
value changes here and nowhere else. What a served model actually uses travels in its Metadata
(cameras and their size, control rate, chunk, history); these are the defaults and the fixed
layout.
"""

from __future__ import annotations

# State and action layout (contracts.md, "State and action layout")
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
STATE_DIM = len(STATE_NAMES)
ACTION_DIM = len(ACTION_NAMES)
GRIPPER_INDEX = 6
GRIPPER_THRESHOLD = 0.5  # a gripper value >= this means closed (actions are thresholded here)
CHUNK = 3  # action steps per Act
HISTORY = 7  # observation steps in the policy's window

# Cameras: eye-on-base and eye-in-hand, square RGB uint8
CAMERA_NAMES = ("base", "wrist")
IMAGE_SIZE = 128  # camera side of the tiny preset and the simulator's default render size
CONTROL_HZ = 10.0  # control rate of the fruit table and of the shipped policies

# Server limits a client may meet
MAX_BATCH = 8  # requests in one model step (palm-serve --max-batch)
MAX_INSTRUCTION_CHARS = 512  # longest instruction (palm-serve --max-instruction-chars)

# Serving options (palm-serve --dtype / --encoder-runtime; palm.policy implements them, README
# "Serving precision and the encoder runtime" gives their cost): fp32, bf16, int8 weights in the
# backbone and the DiT (weight-only, or fbgemm's dynamic int8 on x86 CPUs); the frozen ViT in torch,
# in ONNX Runtime (CPU, fp32) or in ONNX Runtime with int8 matmul weights (onnx-int8)
SERVING_DTYPES = ("fp32", "bf16", "int8", "int8-dynamic")
ENCODER_RUNTIMES = ("torch", "onnx", "onnx-int8")

# palm-serve prints this line, then its URLs, once every transport is bound and the model is warm
READY_PREFIX = "palm-serve: serving"

# One episode seed drives several random streams; each stream mixes in its own key so that the
# streams are independent of each other (values kept from the first runs, for reproducibility).
EXPERT_SEED_OFFSET = 7919  # the scripted expert's noise: default_rng(seed + EXPERT_SEED_OFFSET)
PERTURB_SEED_KEY = 7331  # perturbation steps: default_rng([seed, PERTURB_SEED_KEY])
NOISE_SEED_KEY = 4099  # palm-eval --noise-seed N > 0: the policy's Reset seed from SeedSequence([seed, KEY, N])


def gripper_closed(value: float) -> bool:
    """The robot side's reading of a gripper entry of a state or an action."""
    return float(value) >= GRIPPER_THRESHOLD
