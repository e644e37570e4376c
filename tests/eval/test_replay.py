"""python -m palm.eval.replay on a real recorded episode."""

from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("mujoco")

from palm.data import EpisodeDataset
from palm.data.collect import main as collect
from palm.eval.replay import main, replay_reach


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "ds"
    assert collect(["--episodes", "1", "--out", str(out), "--seed", "9", "--no-progress-bar"]) == 0
    return out


class RecordedActions:
    """A policy that answers each Act with the expert's recorded actions: a perfect reach."""

    model = SimpleNamespace(cfg=SimpleNamespace(history_stride=3, chunk=3))

    def __init__(self, ds):
        self.ds, self.t = ds, 0

    def new_episode(self, instruction, seed=0):
        self.t = 0

    def set_instruction(self, ep, instruction):
        pass

    def step(self, ep, images, state):
        actions = self.ds.episode(0).action[self.t : self.t + 3]
        self.t += 3
        return SimpleNamespace(actions=actions)


def test_the_recorded_actions_score_one_and_the_first_reach_is_counted_apart(recorded):
    ds = EpisodeDataset(recorded)
    r = replay_reach(RecordedActions(ds), ds, [0])
    assert r["reach_cos"] == pytest.approx(1.0) and r["reach_cos_start"] == pytest.approx(1.0)
    assert r["chunks"] > r["chunks_start"] > 0


def test_the_shipped_policy_replays_through_the_cli(recorded, capsys):
    from palm.checkpoint import default_checkpoint_dir

    assert main(["--ckpt", str(default_checkpoint_dir()), "--data", str(recorded), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "served reach cosine" in out and "first 12 steps" in out
    figures = [
        float(w) for w in out.replace(";", " ").split() if w.replace(".", "").replace("-", "").isdigit() and "." in w
    ]
    assert all(-1 <= v <= 1 for v in figures) and len(figures) == 2 and np.isfinite(figures).all()


def test_cli_errors_name_the_flag(recorded, tmp_path, capsys):
    assert main(["--ckpt", str(tmp_path), "--data", str(recorded)]) == 2
    err = capsys.readouterr().err
    assert "--ckpt" in err and "not a PALM checkpoint" in err and "Traceback" not in err
    assert main(["--ckpt", str(tmp_path), "--data", str(tmp_path / "none")]) == 2
    assert "--data" in capsys.readouterr().err
