"""scripts/open_loop_turns.py: the shipped policy served on a recorded episode, its chunk yaws against the expert's."""

import numpy as np
import pytest


def test_agreement_figures_on_hand_made_chunks(load_script):
    script = load_script("open_loop_turns")
    rows = np.array([[0, 0.3, 0.5], [0, -0.1, -0.6], [0, 0.2, -0.4], [0, 0.05, 0.0], [0, -0.15, 0.1]])
    f = script.turn_agreement(rows, min_turn=0.3)
    assert f["acts"] == 5 and f["turning"] == 3
    assert f["sign_agree"] == pytest.approx(2 / 3)
    assert f["policy_turn"] == pytest.approx(0.2) and f["expert_turn"] == pytest.approx(0.5)
    assert f["corr"] == pytest.approx(np.corrcoef([0.3, -0.1, 0.2], [0.5, -0.6, -0.4])[0, 1])
    assert f["policy_turn_when_still"] == pytest.approx(0.1)


def test_the_shipped_policy_is_served_on_the_recorded_episode_every_stride(tmp_path, load_script):
    from palm.checkpoint import default_checkpoint_dir
    from palm.data.collect import main as collect
    from palm.data.format import EpisodeDataset
    from palm.policy import PALMPolicy

    script = load_script("open_loop_turns")
    out = tmp_path / "turns"
    assert (
        collect(
            [
                "--episodes",
                "1",
                "--seed",
                "3",
                "--out",
                str(out),
                "--no-progress-bar",
                "--no-tracks",
                "--nearest-yaw",
                "--turn-within",
                "0.04",
            ]
        )
        == 0
    )
    ds = EpisodeDataset(out)
    policy = PALMPolicy.from_checkpoint(default_checkpoint_dir())
    rows = script.chunk_yaws(policy, ds, [0])
    f, stride, chunk = ds.episode(0), policy.spec.history_stride, policy.spec.chunk
    acts = np.arange(0, f.num_steps - chunk + 1, stride)
    assert len(rows) == len(acts)
    assert np.array_equal(rows[:, 0], f.stage[acts])
    assert np.allclose(rows[:, 2], [f.action[t : t + chunk, script.YAW].sum() for t in acts], atol=1e-6)
    assert np.all(np.abs(rows[:, 1]) <= chunk * 0.2 + 1e-5)  # within the action range the normalizer spans
    assert (np.abs(rows[rows[:, 0] == 0, 2]) > 0.3).any()  # the expert turns above the pineapple
