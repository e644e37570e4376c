"""The evaluation rules on hand-built episode logs with known answers."""

import numpy as np
import pytest

from palm.eval import metrics as M

KINDS = ["pick", "place", "pick", "place"]
OBJS = ["grape", "grape", "orange", "orange"]


def make_log(T=60, subtask=None, held=None, gripper=None, tcp=None, completion=(), server_done=None, events=(), pred=None):
    sub = np.zeros(T, np.int64) if subtask is None else np.asarray(subtask)
    if tcp is None:  # a steady sweep: 1 cm per step along x
        tcp = np.stack([np.arange(T) * 0.01, np.zeros(T), np.full(T, 0.1)], 1)
    return M.EpisodeLog(
        seed=0, condition="none", instruction="x", subtask_kinds=KINDS, subtask_objects=OBJS,
        tcp=np.asarray(tcp, np.float32), gripper=np.zeros(T) if gripper is None else np.asarray(gripper, float),
        held=[None] * T if held is None else held, subtask=sub,
        pred_progress=np.full(T, np.nan, np.float32) if pred is None else np.asarray(pred, np.float32),
        server_subtask=np.full(T, -1), completion_steps=list(completion), server_done_step=server_done, events=list(events),
    )


def test_chain_table_known_answer():
    from palm_client.chain import chain_table, format_chain_table

    t = chain_table([0, 2, 6, 3], 6)
    assert t["in_a_row"] == {1: 0.75, 2: 0.75, 3: 0.5, 4: 0.25, 5: 0.25, 6: 0.25}
    assert t["avg_len"] == pytest.approx(11 / 4) and t["episodes"] == 4 and t["all_done"] == 0.25
    assert "75.0%" in format_chain_table(t) and "2.75" in format_chain_table(t)
    with pytest.raises(ValueError, match=r"completed: expected values in \[0, 6\]"):
        chain_table([7], 6)


def test_clean_log_has_no_failures():
    assert M.failure_modes(make_log()) == {"repeat": [], "skip": [], "premature_stop": [], "switch_ahead": []}


def test_switch_ahead_needs_ten_steps_ahead():
    log = make_log(30)
    log.server_subtask = np.array([0] * 5 + [1] * 9 + [0] * 2 + [2] * 14)
    ev = M.switch_ahead_events(log)
    assert ev == [{"rule": "A", "step": 16, "server_subtask": 2, "subtask": 0}]
    assert M.switch_ahead_events(make_log(30)) == []  # no server: -1 is never ahead


def test_repeat_r1_regrasp_of_a_placed_fruit():
    T = 30
    sub = np.array([0] * 5 + [1] * 5 + [2] * 20)
    held = [None] * T
    for t in range(2, 8):
        held[t] = "grape"
    for t in range(15, 18):
        held[t] = "grape"  # grape was placed (subtask 1 done at step 10): grasping it again
    ev = M.repeat_events(make_log(T, sub, held, completion=[5, 10]))
    assert [e["rule"] for e in ev] == ["R1"] and ev[0]["step"] == 15


def test_repeat_r2_three_failed_grasps_in_one_subtask():
    g = np.zeros(40)
    for a in (2, 12, 22):
        g[a : a + 5] = 1  # closes then opens three times
    ev = M.repeat_events(make_log(40, gripper=g))
    assert [e["rule"] for e in ev] == ["R2"] and ev[0]["step"] == 27
    # two cycles are not enough, nor three spread over different subtasks
    g2 = g.copy()
    g2[22:27] = 0
    assert M.repeat_events(make_log(40, gripper=g2)) == []
    sub = np.array([0] * 10 + [1] * 10 + [2] * 20)
    assert M.repeat_events(make_log(40, subtask=sub, gripper=g)) == []
    # a perturbation between the cycles restarts the count
    assert M.repeat_events(make_log(40, gripper=g, events=[{"kind": "relocate", "step": 15}])) == []


def test_repeat_r3_dithering_in_place_but_not_a_pick():
    T = 40
    tcp = np.zeros((T, 3))
    tcp[:, 0] = 0.3 + 0.005 * (np.arange(T) % 2)  # 5 mm back and forth every step
    ev = M.repeat_events(make_log(T, tcp=tcp))
    assert ev and ev[0]["rule"] == "R3" and ev[0]["path_m"] == pytest.approx(0.1)
    pick = np.zeros((T, 3))  # down 12 cm and up again: a large excursion, never dithering
    pick[:, 2] = 0.15 - 0.12 * np.sin(np.linspace(0, np.pi, T))
    assert M.repeat_events(make_log(T, tcp=pick)) == []


def test_skip_grasping_a_later_subtasks_fruit():
    held = [None] * 20
    held[5:9] = ["orange"] * 4  # current subtask 0 is "pick grape"; orange is subtask 2's fruit
    ev = M.skip_events(make_log(20, held=held))
    assert ev == [{"rule": "S", "step": 5, "fruit": "orange", "current_subtask": 0, "its_subtask": 2}]
    held[5:9] = ["grape"] * 4
    assert M.skip_events(make_log(20, held=held)) == []


def test_premature_stop_still_for_30_steps_or_server_done_early():
    T = 60
    tcp = np.zeros((T, 3))
    tcp[:20, 0] = np.arange(20) * 0.01
    tcp[20:, 0] = 0.19 + np.arange(40) * 0.0005  # creeping at 0.5 mm per step
    ev = M.premature_stop_events(make_log(T, tcp=tcp))
    assert [e["rule"] for e in ev] == ["P1"] and ev[0]["step"] == 19
    tcp[50:, 0] += np.arange(10) * 0.01  # moves again at step 50: only 30 still steps, still counts
    assert len(M.premature_stop_events(make_log(T, tcp=tcp))) == 1
    assert M.premature_stop_events(make_log(T, server_done=30, completion=[10, 20])) == [{"rule": "P2", "step": 30, "completed": 2}]
    # declared done after the simulator finished everything: no event
    assert M.premature_stop_events(make_log(T, server_done=55, completion=[10, 20, 30, 40])) == []


def test_premature_stop_ignores_stillness_after_success():
    T = 60
    tcp = np.zeros((T, 3))
    tcp[:10, 0] = np.arange(10) * 0.01
    tcp[10:, 0] = 0.09  # still after completing everything at step 10
    assert M.premature_stop_events(make_log(T, tcp=tcp, completion=[3, 5, 7, 10])) == []


def test_true_progress_from_rollout_keyframes():
    T = 25
    sub = np.array([0] * 10 + [1] * 10 + [2] * 5)
    held = [None] * T
    for t in range(6, 18):
        held[t] = "grape"  # grasp begins at step 6
    g = np.zeros(T)
    g[5:16] = 1  # opens at step 16
    log = make_log(T, sub, held, gripper=g, completion=[10, 20])
    tp = M.true_progress(log)
    np.testing.assert_allclose(tp[[0, 3, 6, 9]], [0, 0.3, 0.6, 1.0], atol=1e-6)
    np.testing.assert_allclose(tp[[10, 16, 19]], [0, 0.7, 1.0], atol=1e-6)
    assert np.isnan(tp[20:]).all()  # subtask 2 never finished: unknown


def test_progress_error():
    T = 25
    sub = np.array([0] * 10 + [1] * 15)
    tp_pred = np.linspace(0, 1, T)
    log = make_log(T, sub, completion=[10], pred=tp_pred)
    e = M.progress_error([log])
    truth = M.true_progress(log)[:10]
    assert e["steps"] == 10 and e["mae"] == pytest.approx(np.abs(tp_pred[:10] - truth).mean())


def test_palm_eval_is_torch_free():
    import subprocess
    import sys

    code = "import sys, palm.eval.cli, palm.eval.sim_cli, palm.eval.rollout, palm.eval.report; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_grasp_attempts_measure_each_close_in_a_pick():
    T = 40
    sub = np.array([0] * 30 + [1] * 10)
    grip = np.zeros(T)
    grip[5:9] = 1  # a close 1 cm from the grape, which it then holds
    grip[15:18] = 1  # a close 5 cm from it: nothing held
    grip[32:35] = 1  # a close during the place subtask: not a grasp attempt
    tcp = np.zeros((T, 3))
    tcp[5, 0], tcp[15, 1] = 0.01, 0.05
    held = [None] * T
    held[8] = "grape"
    held[20] = "orange"  # another fruit held does not count
    log = make_log(T=T, subtask=sub, gripper=grip, tcp=tcp, held=held)
    assert M.grasp_attempts(log) == []  # no fruit positions recorded: nothing to measure
    log.target_xy = np.zeros((T, 2), np.float32)
    att = M.grasp_attempts(log)
    assert [(a["step"], a["distance_cm"], a["held"]) for a in att] == [(5, 1.0, True), (15, 5.0, False)]
    s = M.grasp_summary([log, make_log(T=T)])
    assert s["closes"] == 2 and s["per_episode"] == 1.0 and s["median_cm"] == 3.0 and s["near"] == 0.5 and s["held"] == 0.5
    assert M.grasp_summary([make_log()])["median_cm"] is None


def test_stage_agreement_counts_agree_behind_and_ahead_per_step():
    log = make_log(T=8, subtask=[0, 0, 0, 0, 1, 1, 1, 1])
    log.pred_stage = np.array([-1, 0, 0, 1, 0, 1, 1, 2])  # step 0: before the first answer (no stage)
    st = M.stage_agreement([log, make_log(T=3)])  # the second log has no model (expert): not counted
    assert st["steps"] == 7
    assert st["agree"] == pytest.approx(4 / 7) and st["behind"] == pytest.approx(1 / 7) and st["ahead"] == pytest.approx(2 / 7)
    assert st["by_subtask"] == pytest.approx([2 / 3, 2 / 4])
    assert M.stage_agreement([make_log(T=3)]) == {"steps": 0}
    # settled: at least SETTLED_STEPS from the simulator's switch (here at step 12 of 40)
    long = make_log(T=40, subtask=[0] * 12 + [1] * 28)
    long.pred_stage = np.array([0] * 12 + [0] * 5 + [1] * 20 + [0] * 3)  # lags 5 steps, falls back at the end
    settled = M.stage_agreement([long])["settled"]
    assert settled["steps"] == 3 + 18  # steps 0-2 and 22-39
    assert settled["behind"] == pytest.approx(3 / 21) and settled["agree"] == pytest.approx(18 / 21)
