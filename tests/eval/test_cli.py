"""palm-eval end to end: on the scripted expert, and on 2 episodes against a live palm-serve."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mujoco")

from palm.eval.cli import main
from palm.eval.report import markdown
from palm.sim.task import PAPER_VARIANT
from palm_client.serve_process import ServeProcess


def test_expert_completes_everything_with_no_failures(tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(["--policy", "expert", "--episodes", "2", "--perturb", "relocate", "--workers", "2", "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    for cond in ("none", "relocate"):
        c = res["conditions"][cond]
        assert c["avg_len"] == 6.0 and c["in_a_row"]["6"] == 1.0
        assert c["failure_rates"] == {"repeat": 0.0, "skip": 0.0, "premature_stop": 0.0, "switch_ahead": 0.0}
    assert all(len(e["perturbations"]) == 2 for e in res["conditions"]["relocate"]["episodes_detail"])
    assert [e["seed"] for e in res["conditions"]["relocate"]["episodes_detail"]] == [0, 1]  # in seed order
    md = (out / "results.md").read_text()
    assert "| none | 100.0% | 100.0% | 100.0% | 100.0% | 100.0% | 100.0% | 6.00 |" in md
    assert "2 episodes per condition, seeds 0-1" in md
    assert "| relocate | 0 | 0 | 0 | 0 | 0 | 0 | 2 |" in md  # episodes by subtasks completed in a row
    assert "Made by `palm-eval --policy expert --episodes 2 --perturb relocate" in md
    assert (out / "chain.png").stat().st_size > 1000 and (out / "progress_relocate_seed0.png").is_file()
    assert "Avg. Len." in capsys.readouterr().out
    assert "skipped" not in md
    # an event that found no room on the table is listed under the tables, with its seed and step
    res["conditions"]["relocate"]["episodes_detail"][1]["perturbations"][0] = {
        "kind": "relocate", "step": 42, "skipped": "no free spot of radius 0.075 m on the table for the perturbation"}
    assert "- relocate: 1 of 4 perturbation events skipped, nothing changed" in markdown(res)
    assert "seed 1 at step 42" in markdown(res)
    # the grasp table's legend goes with the table: a run without a close of the gripper has neither
    assert "The grasp table counts" in md
    for c in res["conditions"].values():
        c["grasps"] = {"closes": 0}
    assert "gripper closes in picks" not in markdown(res) and "The grasp table counts" not in markdown(res)


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    """A real palm-serve --preset tiny --random-init on a free port (stopped after the module)."""
    log = tmp_path_factory.mktemp("srv") / "server.log"
    with ServeProcess(["--preset", "tiny", "--random-init"], log) as srv:
        yield srv


def test_two_episodes_against_a_live_server(live_server, tmp_path):
    out = tmp_path / "ev"
    assert main(["--server", live_server.url, "--episodes", "2", "--max-steps", "15", "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    c = res["conditions"]["none"]
    assert c["episodes"] == 2 and len(c["episodes_detail"]) == 2
    assert res["policy_name"].startswith("palm") or "tiny" in res["policy_name"]
    assert all(1 <= e["steps"] <= 15 for e in c["episodes_detail"])
    assert (out / "progress_none_seed0.png").is_file() and (out / "progress_none_seed1.png").is_file()
    # every step after an answer has the model's stage (random weights: any of its max_stages)
    assert c["stage"]["steps"] == sum(e["steps"] for e in c["episodes_detail"])
    assert "The model's stage head against the simulator's current subtask" in (out / "results.md").read_text()


def test_no_progress_ablation_against_a_live_server(live_server, tmp_path):
    out = tmp_path / "ev"
    assert main(["--server", live_server.url, "--episodes", "1", "--max-steps", "9", "--no-progress", "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["no_progress"] and not res["stop_on_done"]
    assert res["conditions"]["none"]["episodes_detail"][0]["steps"] == 9  # runs the whole budget


def test_noise_seed_resets_the_policy_with_another_seed_on_the_same_layouts(live_server, tmp_path):
    """--noise-seed N sends each episode's Reset a seed mixed from (episode seed, N): other sampling noise,
    the same scene seeds; 0 sends the episode seed itself, as before the flag."""
    from palm.eval.rollout import policy_seed

    seeds = {}
    for noise in (0, 1, 2):
        out = tmp_path / f"ev{noise}"
        argv = ["--server", live_server.url, "--episodes", "2", "--seed", "7", "--max-steps", "3", "--out", str(out)]
        assert main([*argv, "--quiet", "--noise-seed", str(noise)]) == 0
        res = json.loads((out / "results.json").read_text())
        assert res["noise_seed"] == noise
        assert [e["seed"] for e in res["conditions"]["none"]["episodes_detail"]] == [7, 8]  # the layouts' seeds
        seeds[noise] = [policy_seed(s, noise) for s in (7, 8)]
    assert seeds[0] == [7, 8]
    assert len({s for draw in seeds.values() for s in draw}) == 6 and all(0 <= s < 2**63 for s in seeds[2])
    log = live_server.log_path.read_text()
    for draw in seeds.values():
        assert all(f"seed={s} " in log for s in draw)  # the server was reset with exactly these
    assert "noise draw 2" in (tmp_path / "ev2" / "results.md").read_text()


def test_its_own_server_answers_one_act_at_a_time_so_workers_do_not_change_the_roll_outs(tmp_path):
    """A micro-batch rounds differently from a single Act and parts closed-loop roll-outs: the server palm-eval
    starts gets --max-batch 1, so --workers 2 gives the episodes --workers 1 gives."""
    details = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        argv = ["--preset", "tiny", "--random-init", "--episodes", "2", "--workers", str(workers), "--max-steps", "12"]
        assert main([*argv, "--out", str(out), "--quiet"]) == 0
        acts = [line for line in (out / "server.log").read_text().splitlines() if "event=act " in line]
        assert len(acts) == 8 and all(" batch=1 " in line for line in acts)  # 2 episodes x 4 Acts, one at a time
        res = json.loads((out / "results.json").read_text())
        assert res["server_max_batch"] == 1
        details[workers] = [{k: e[k] for k in ("seed", "steps", "grasps", "completed")}
                            for e in res["conditions"]["none"]["episodes_detail"]]
    assert sorted(details[1], key=lambda e: e["seed"]) == sorted(details[2], key=lambda e: e["seed"])


def test_starts_and_stops_its_own_server(tmp_path):
    out = tmp_path / "ev"
    assert main(["--preset", "tiny", "--random-init", "--episodes", "1", "--max-steps", "6", "--out", str(out), "--quiet"]) == 0
    log = (out / "server.log").read_text()
    assert "serving" in log and "event=stopped" in log


def test_the_simulators_switch_opens_one_server_episode_per_subtask(tmp_path):
    """--switch simulator: each subtask is its own server episode with only that subtask's instruction, opened when
    the simulator's detectors complete the one before, its noise seed the episode's plus the subtask's index. On v6,
    the last checkpoint trained on the subtask instructions (the shipped v7 keeps the whole task's, so every Reset
    would log that one)."""
    out = tmp_path / "ev"
    v6 = Path(__file__).resolve().parents[2] / "training" / "fruit-tiny-cnn-turn-descend-dagger"
    argv = ["--ckpt", str(v6), "--episodes", "1", "--seed", "30", "--max-steps", "90", "--switch", "simulator"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    episode = res["conditions"]["none"]["episodes_detail"][0]
    assert (res["switch"], res["instruction_mode"]) == ("simulator", "subtask")  # v6's, from Metadata
    assert 1 <= episode["completed"] < 6, "seed 30 should complete a subtask in 90 steps with v6"
    resets = [line for line in (out / "server.log").read_text().splitlines() if "event=reset " in line]
    instructions = PAPER_VARIANT.subtask_instructions
    assert len(resets) == episode["completed"] + 1
    for k, line in enumerate(resets):
        assert f" seed={30 + k} subtasks=1 instruction='{instructions[k]}'" in line, line


def test_help_and_argument_errors():
    r = subprocess.run([sys.executable, "-m", "palm.eval.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "Avg. Len." in r.stdout and "--no-progress" in r.stdout and "Premature Stop" in r.stdout
    assert main(["--episodes", "1"]) == 2
    assert main(["--preset", "tiny", "--random-init", "--no-progress", "--switch", "simulator"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["--policy", "expert", "--perturb", "earthquake"])
    assert exc.value.code == 2


def test_ckpt_starts_palm_serve_on_a_checkpoint(tmp_path):
    """--ckpt DIR: a real checkpoint directory (a micro model at 32 px) served by a palm-serve it starts."""
    pytest.importorskip("torch")
    from palm.checkpoint import save_checkpoint
    from palm.model.palm import PALM
    from palm.testing import micro_config

    ckpt = save_checkpoint(PALM(micro_config(), with_heads=False), tmp_path / "ckpt", model_name="palm-micro-test")
    out = tmp_path / "ev"
    assert main(["--ckpt", str(ckpt), "--episodes", "1", "--max-steps", "6", "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["policy_name"].startswith("palm-micro-test") and res["image_size"] == 32 and res["ckpt"] == str(ckpt)
    assert res["conditions"]["none"]["episodes_detail"][0]["steps"] >= 1


def test_palm_demo_ends_with_a_summary_and_keeps_the_server_log_out_of_the_terminal(tmp_path, capsys):
    from palm.eval.demo import main as demo

    out = tmp_path / "demo"
    assert demo(["--preset", "tiny", "--random-init", "--max-steps", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "event=act" not in text  # the server's per-Act log lines go to the log file
    assert "event=act" in (out / "server.log").read_text()
    tail = text[text.index("palm-demo: done."):]
    assert "subtasks completed in a row on average" in tail and "control steps/s" in tail
    for name in ("episode000_seed0.mp4", "episode000_seed0_progress.png", "summary.json", "server.log"):
        assert str(out / name) in tail, name


def test_every_worker_connects_with_the_credentials(tmp_path):
    """--workers 2 against a server that wants a token: each worker process presents --token-file."""
    tokens = tmp_path / "tokens.txt"
    tokens.write_text("s3cret-token-for-eval\n")
    with ServeProcess(["--preset", "tiny", "--random-init", "--auth-token-file", str(tokens), "--zmq-port", "0"],
                      tmp_path / "server.log", env={"OMP_NUM_THREADS": "1"}) as srv:
        out = tmp_path / "ev"
        argv = ["--server", srv.url, "--episodes", "2", "--workers", "2", "--max-steps", "3", "--out", str(out), "--quiet"]
        assert main(argv) == 2  # no token: refused, in one line
        assert main([*argv, "--token-file", str(tokens), "--timeout", "30"]) == 0
        res = json.loads((out / "results.json").read_text())
        assert res["conditions"]["none"]["episodes"] == 2
