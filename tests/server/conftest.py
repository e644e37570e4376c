"""Shared fixtures of the server tests: one tiny random PALM policy, real servers on loopback."""

import numpy as np
import pytest


@pytest.fixture(scope="session")
def policy():
    import torch

    torch.set_num_threads(1)
    from palm.policy import PALMPolicy

    return PALMPolicy.random_init("tiny", device="cpu", dtype="fp32", seed=0)


@pytest.fixture
def server(policy):
    from palm_server.testing import running_server

    with running_server(policy) as srv:
        yield srv


def observation(spec, rng: np.random.Generator):
    """A valid observation for `spec`: random RGB images at the advertised size and a state."""
    images = {name: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for name, h, w in spec.cameras}
    state = rng.normal(0, 0.1, 7).astype(np.float32)
    state[6] = 0.0
    return images, state


@pytest.fixture
def make_obs(policy):
    """make_obs(seed) -> (images, state), the same for the same seed."""
    return lambda seed=0: observation(policy.spec, np.random.default_rng(seed))
