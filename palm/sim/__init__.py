"""The MuJoCo fruit table: scene, task variants, scripted expert, labels, perturbations.

Torch-free by design (a robot PC or a data worker imports it without the model's stack).

    import gymnasium as gym, palm.sim
    env = gym.make("palm/FruitTable-v0", image_size=128)
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):  # PyOpenGL needs the same headless platform
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import gymnasium as _gym  # noqa: E402

from palm.sim.env import CAMERAS, CONTROL_HZ, FruitTableEnv  # noqa: E402
from palm.sim.expert import ScriptedExpert, run_expert_episode  # noqa: E402
from palm.sim.labels import progress_labels, stack_tracks  # noqa: E402
from palm.sim.task import PAPER_INSTRUCTION, PAPER_VARIANT, Subtask, TaskVariant, sample_variant  # noqa: E402

ENV_ID = "palm/FruitTable-v0"
if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="palm.sim.env:FruitTableEnv", max_episode_steps=None)

__all__ = [
    "CAMERAS", "CONTROL_HZ", "ENV_ID", "FruitTableEnv", "PAPER_INSTRUCTION", "PAPER_VARIANT",
    "ScriptedExpert", "Subtask", "TaskVariant", "progress_labels", "run_expert_episode",
    "sample_variant", "stack_tracks",
]
