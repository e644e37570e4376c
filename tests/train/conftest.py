import os
import subprocess
import sys

import pytest


@pytest.fixture(scope="session")
def expert_dataset(tmp_path_factory):
    """Two real expert demonstrations from the simulator, labelled by palm-collect."""
    out = tmp_path_factory.mktemp("data") / "fruit"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    subprocess.run([sys.executable, "-m", "palm.data.collect", "--episodes", "2", "--out", str(out), "--seed", "5", "--no-progress-bar"],
                   check=True, env=env, capture_output=True, timeout=300)
    return out
