"""Shared fixtures of the simulator tests: one env per module (building the GL context costs)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from palm.sim import FruitTableEnv  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = FruitTableEnv(image_size=96, render_images=False)
    yield e
    e.close()


@pytest.fixture(scope="module")
def render_env():
    e = FruitTableEnv(image_size=96, render_images=True)
    yield e
    e.close()
