"""scripts/first_pick_by_yaw.py: the yaw it splits by is the expert's, and the split counts episodes."""

import json

import numpy as np


def test_the_yaw_is_the_one_the_expert_turns_to(load_script):
    from palm.sim.env import FruitTableEnv
    from palm.sim.expert import ScriptedExpert

    script = load_script("first_pick_by_yaw")
    env = FruitTableEnv(render_images=False)
    for seed in range(4):
        yaw = script.grasp_yaw(env, seed)
        assert yaw is not None and 0 <= yaw <= np.pi / 2  # the paper variant starts with the pineapple
        expert = ScriptedExpert(env, seed)  # before its first subtask: no yaw noise yet
        assert abs(expert._grasp_yaw("pineapple")) == yaw
    env.close()


def test_split_counts_first_picks_either_side_of_the_band(load_script):
    script = load_script("first_pick_by_yaw")
    rows = [(1.5, False), (1.4, True), (0.3, True), (0.1, True), (0.5, False)]  # (|yaw|, first pick completed)
    assert script.split(rows, 0.3) == (
        "first pick 1/2 (0.50) within 0.3 rad of the flip, 2/3 (0.67) elsewhere: difference +0.17 (SE 0.45)"
    )
    assert script.split(rows[2:], 0.3) == "3 episodes: none on one side of the split"


def test_main_reads_results_folders(tmp_path, monkeypatch, capsys, load_script):
    from palm.sim.env import FruitTableEnv

    script = load_script("first_pick_by_yaw")
    episodes = [{"seed": s, "completed": c} for s, c in [(0, 0), (1, 2), (2, 1), (3, 6)]]
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        summary = {"conditions": {"none": {"episodes_detail": episodes}}}
        (tmp_path / name / "results.json").write_text(json.dumps(summary))
    env = FruitTableEnv(render_images=False)
    rows = [(script.grasp_yaw(env, e["seed"]), e["completed"] > 0) for e in episodes]
    env.close()
    band = float(np.pi / 2 - np.median([yaw for yaw, _ in rows]))  # two seeds either side
    monkeypatch.setattr(
        "sys.argv", ["first_pick_by_yaw.py", str(tmp_path / "a"), str(tmp_path / "b"), f"--band={band}"]
    )
    script.main()
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        f"{tmp_path / 'a'}: {script.split(rows, band)}",
        f"{tmp_path / 'b'}: {script.split(rows, band)}",
        f"all: {script.split(rows * 2, band)}",
    ]
    assert "/2 (" in lines[0] and "none on one side" not in lines[0]
