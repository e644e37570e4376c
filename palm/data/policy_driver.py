"""A trained policy as the driver of palm-collect's detours (`--detour-policy CKPT`): DAgger-style
data, the states the policy itself drifts into, labelled with the scripted expert's way back.

The policy answers in-process (CPU, one torch thread per collect worker) as palm-serve would for
a client that Acts every `history_stride` steps: it sees every such step's frames and state,
whether or not it is driving, so its history is the one it would have in closed loop. Its
instruction is the simulator's current subtask (the switch is the simulator's, not the policy's
progress), so the detours teach the motion, not the switching; a model without a progress channel
(the "PALM (no progress)" ablation) is told the whole task, as `palm-eval --no-progress` serves it.
"""

from __future__ import annotations

import numpy as np
import torch

from palm.policy import PALMPolicy


class PolicyDriver:
    """driver.reset(seed, instruction) after env.reset; driver.observe(obs, instruction) before every
    step's action; driver.action() is the next action (7,) of the policy's current chunk."""

    def __init__(self, ckpt: str):
        torch.set_num_threads(1)
        self.policy = PALMPolicy.from_checkpoint(ckpt)
        self.stride = self.policy.cfg.history_stride
        self.episode, self.chunk, self.t = None, None, 0

    def instruction(self, info: dict) -> str:
        """What the policy is told in the simulator's state `info` (the env's info dict)."""
        return info["subtask_instruction"] if self.policy.spec.instruction_mode == "subtask" else info["instruction"]

    def reset(self, seed: int, instruction: str) -> None:
        self.episode, self.chunk, self.t = self.policy.new_episode(instruction, seed=seed), None, 0

    def observe(self, obs: dict, instruction: str) -> None:
        if self.t % self.stride == 0:
            self.policy.set_instruction(self.episode, instruction)
            self.chunk = self.policy.step(self.episode, obs["images"], obs["state"]).actions  # (chunk, 7)
        self.t += 1

    def action(self) -> np.ndarray:
        return self.chunk[(self.t - 1) % self.stride]
