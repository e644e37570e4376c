"""The scripted expert through `palm-sim --policy expert` (no rendering: fast)."""

from palm.eval import sim_cli


def test_expert_completes_all_six_subtasks_on_95_percent_of_20_seeds(capsys):
    summary = sim_cli.run(["--policy", "expert", "--episodes", "20", "--seed", "0"])
    out = capsys.readouterr().out
    assert "subtasks in a row" in out
    assert summary["episodes"] == 20
    assert summary["all_done"] >= 0.95, summary["episodes_detail"]
    for ep in summary["episodes_detail"]:
        assert ep["subtask_count"] == 6
        assert ep["steps"] < 250  # a few hundred control steps at most for six subtasks


def test_expert_solves_random_variants():
    summary = sim_cli.run(["--policy", "expert", "--episodes", "6", "--seed", "100", "--variant", "random",
                            "--quiet"])
    assert summary["all_done"] >= 5 / 6
    counts = {ep["subtask_count"] for ep in summary["episodes_detail"]}
    assert counts <= {2, 4, 6}


def test_expert_records_keyframes_inside_their_subtasks(env):
    from palm.sim import progress_labels, run_expert_episode

    indices = []
    res = run_expert_episode(env, seed=3, on_step=lambda obs, a, info: indices.append(info["subtask_index"]))
    assert res["success"]
    kinds = [(k["kind"], k["subtask"]) for k in res["keyframes"]]
    assert kinds == [("grasp_contact", 0), ("release", 1), ("grasp_contact", 2), ("release", 3),
                     ("grasp_contact", 4), ("release", 5)]
    # subtask being worked on at each observation t = the index before step t
    worked = [0] + indices[:-1]
    progress = progress_labels(worked, res["keyframes"])
    assert progress.min() >= 0 and progress.max() <= 1
    for s in range(6):
        p = progress[[i for i, w in enumerate(worked) if w == s]]
        assert p[0] == 0.0 and p[-1] == 1.0
        assert (p[1:] >= p[:-1]).all()  # monotone within a subtask
    kf = res["keyframes"][0]
    assert abs(progress[kf["step"]] - 0.6) < 1e-6  # the grasp-contact anchor


def test_progress_labels_from_anchors_with_a_retried_grasp():
    from palm.sim import progress_labels

    index = [0] * 11 + [1] * 5
    keyframes = [{"step": 2, "kind": "grasp_contact", "subtask": 0},  # a failed first attempt
                 {"step": 8, "kind": "grasp_contact", "subtask": 0},
                 {"step": 13, "kind": "release", "subtask": 1}]
    p = progress_labels(index, keyframes)
    assert p[0] == 0 and abs(p[8] - 0.6) < 1e-6 and p[10] == 1.0
    assert abs(p[4] - 0.6 * 4 / 8) < 1e-6  # linear between the anchors
    assert p[11] == 0 and abs(p[13] - 0.7) < 1e-6 and p[15] == 1.0
