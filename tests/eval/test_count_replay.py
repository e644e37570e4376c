"""The count replay reads a real palm-eval run (a real palm-serve on loopback, the real simulator) and runs palm-serve's
own SubtaskTracker over the logged progress: under the rule the server used it gives back the server's own counts."""

import gzip

import pytest

pytest.importorskip("mujoco")

from palm.eval.cli import main as palm_eval
from palm.eval.count_replay import main, read_run, replay, summarize


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Two 12-step episodes (4 Acts each) on random tiny weights, served with phi 0: every Act completes a subtask."""
    out = tmp_path_factory.mktemp("count") / "ev"
    flags = ("progress-threshold=0.0", "min-subtask-steps=1", "progress-confirm-acts=1")
    rule = [f"--serve-arg=--{flag}" for flag in flags]
    argv = ["--preset", "tiny", "--random-init", "--episodes", "2", "--max-steps", "12", "--out", str(out), "--quiet"]
    assert palm_eval([*argv, *rule]) == 0
    return out


def test_the_servers_own_rule_replays_to_its_logged_counts(run):
    episodes = read_run(run)
    assert sorted(e["seed"] for e in episodes) == [0, 1] and all(e["count"] == 6 for e in episodes)
    for e in episodes:
        assert len(e["progress"]) == 4 and e["logged"] == [1, 2, 3, 4]
        assert replay(e["progress"], e["count"], 0.0, 1, 1, 1) == e["logged"]
        assert replay(e["progress"], e["count"], 0.0, 2, 1, 2) == [0, 1, 1, 2]  # two confirming Acts per subtask
    r = summarize(episodes, 0.0, 1, 1, 1)
    # nothing is completed in 12 steps, while the count reached 4
    assert (r["episodes"], r["ahead"], r["mean_error"], r["early_done"]) == (2, 1.0, 4.0, 0)


def test_the_cli_prints_one_row_per_rule_and_reads_a_gzipped_log(run, tmp_path, capsys):
    packed = tmp_path / "packed"
    packed.mkdir()
    (packed / "results.json").write_bytes((run / "results.json").read_bytes())
    (packed / "server.log.gz").write_bytes(gzip.compress((run / "server.log").read_bytes()))
    assert main([str(packed), "--threshold", "0", "0.5", "--confirm", "1", "2", "--dwell", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("2 episodes") and out.count("\n| 0 |") == 2 and out.count("\n| 0.5 |") == 2
    assert "| 0 | 1 | 1 | 0% | 100% | 0% | +4.00 | 0 |" in out
    assert main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "runs:" in err and "has no results.json" in err and "Traceback" not in err
