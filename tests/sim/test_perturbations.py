"""Each perturbation changes what it should, and only that."""

import numpy as np
import pytest

from palm.sim import perturb as perturb_module
from palm.sim.perturb import PerturbationSkipped, add_distractors, apply_perturbation, relocate, set_lighting
from palm.sim.scene import DISTRACTORS, FRUITS
from palm.eval import sim_cli


def _snapshot(env):
    return {
        "qpos": env.data.qpos.copy(),
        "body_pos": env.model.body_pos.copy(),
        "light": env.model.light_diffuse.copy(),
        "headlight": env.model.vis.headlight.diffuse.copy(),
    }


def _free_qpos(env, body):
    adr = env.model.jnt_qposadr[env.model.body(body).jntadr[0]]
    return slice(adr, adr + 7)


@pytest.fixture()
def scene(render_env):
    render_env.reset(seed=21)
    return render_env


def test_relocation_moves_only_the_target_fruit(scene):
    before = _snapshot(scene)
    ev = relocate(scene)
    after = _snapshot(scene)
    assert ev.kind == "relocate" and ev.detail["object"] == "pineapple"
    moved = _free_qpos(scene, "pineapple")
    assert np.linalg.norm(after["qpos"][moved][:2] - before["qpos"][moved][:2]) > 0.03
    rest = np.ones(len(before["qpos"]), bool)
    rest[moved] = False
    assert np.array_equal(after["qpos"][rest], before["qpos"][rest])
    assert np.array_equal(after["light"], before["light"])
    assert np.array_equal(after["body_pos"], before["body_pos"])


def test_relocation_lands_on_a_free_spot(scene):
    for _ in range(5):
        relocate(scene, "orange")
        p = scene.body_pose("orange")[0]
        for other in ["pineapple", "grape", "white_plate", "white_bowl", "blue_bowl"]:
            assert np.linalg.norm(scene.body_pose(other)[0][:2] - p[:2]) > 0.06


def test_lighting_changes_the_pixels_and_nothing_physical(scene):
    img0 = scene.images()
    before = _snapshot(scene)
    ev = set_lighting(scene, "dim")
    img1 = scene.images()
    after = _snapshot(scene)
    assert ev.kind == "lighting"
    assert np.array_equal(after["qpos"], before["qpos"])
    assert np.array_equal(after["body_pos"], before["body_pos"])
    assert not np.allclose(after["light"], before["light"])
    assert img1["base"].mean() < img0["base"].mean() - 10
    set_lighting(scene, "warm")
    warm = scene.images()["base"].astype(float)
    assert warm[..., 0].mean() - warm[..., 2].mean() > img0["base"][..., 0].mean() - img0["base"][..., 2].mean()
    # reset restores the default lights
    scene.reset(seed=21)
    assert np.array_equal(scene.model.light_diffuse, before["light"])


def test_distractors_appear_near_the_target_and_nothing_else_moves(scene):
    before = _snapshot(scene)
    ev = add_distractors(scene, 2)
    after = _snapshot(scene)
    assert len(ev.detail["objects"]) == 2
    target = scene.body_pose("pineapple")[0]
    changed = np.zeros(len(before["qpos"]), bool)
    for name in ev.detail["objects"]:
        sl = _free_qpos(scene, name)
        changed[sl] = True
        p = scene.body_pose(name)[0]
        assert p[2] > 0 and np.linalg.norm(p[:2] - target[:2]) < 0.3
    assert np.array_equal(after["qpos"][~changed], before["qpos"][~changed])
    assert np.array_equal(after["light"], before["light"])
    for f in FRUITS:
        sl = _free_qpos(scene, f.name)
        assert np.array_equal(after["qpos"][sl], before["qpos"][sl])
    # they show up in the base camera's segmentation
    seg = scene.ground_truth()["cameras"]["base"]["segmentation"]
    for name in ev.detail["objects"]:
        assert (seg == scene.model.body(name).id).sum() > 3
    parked = [d.name for d in DISTRACTORS if d.name not in ev.detail["objects"]]
    assert all(scene.body_pose(n)[0][2] < -0.1 for n in parked)


def test_palm_sim_injects_perturbations_at_the_given_steps(tmp_path):
    summary = sim_cli.run(["--policy", "expert", "--episodes", "1", "--seed", "3", "--quiet",
                            "--perturb", "relocate@4", "--perturb", "lighting@6", "--perturb", "distractors@random"])
    events = summary["episodes_detail"][0]["events"]
    kinds = {e["kind"]: e["step"] for e in events}
    assert kinds["relocate"] == 4 and kinds["lighting"] == 6 and "distractors" in kinds
    # the expert recovers from the relocation (it replans from the fruit's new pose)
    assert summary["all_done"] == 1.0


def test_bad_perturbation_flag_names_the_choices(capsys):
    with pytest.raises(SystemExit) as exc:
        sim_cli.build_parser().parse_args(["--perturb", "earthquake@3"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1
    assert err.startswith("palm-sim: --perturb: kind must be one of relocate, lighting, distractors, got 'earthquake'")


def test_one_perturbation_vocabulary_and_schedule():
    from palm.sim.perturb import PERTURB_WINDOW, Perturbation, parse_perturbations, perturbation_schedule

    specs = parse_perturbations("relocate,lighting@7, distractors@random")
    assert [p.label for p in specs] == ["relocate", "lighting@7", "distractors@random"]
    sched = perturbation_schedule(specs, seed=5)
    assert sched == perturbation_schedule(specs, seed=5) != perturbation_schedule(specs, seed=6)
    kinds = [k for _, k in sched]
    assert kinds.count("relocate") == 2 and kinds.count("lighting") == 1 and kinds.count("distractors") == 1
    assert (7, "lighting") in sched and sched == sorted(sched)
    assert all(PERTURB_WINDOW[0] <= s < PERTURB_WINDOW[1] for s, k in sched if k != "lighting")
    # KIND alone is the paper's protocol, at the steps palm-eval has always drawn for a seed
    rng = np.random.default_rng([3, 7331])
    assert perturbation_schedule([Perturbation("relocate")], 3) == [
        (int(s), "relocate") for s in sorted(rng.choice(np.arange(*PERTURB_WINDOW), size=2, replace=False))]
    for bad in ("relocate@soon", "earthquake"):
        with pytest.raises(ValueError, match="KIND|kind must be one of"):
            Perturbation.parse(bad)


@pytest.mark.parametrize("kind", ["relocate", "distractors"])
def test_a_perturbation_with_no_room_on_the_table_is_skipped_not_fatal(scene, monkeypatch, kind):
    # a crowded table: the placement area shrunk onto the white plate, where nothing else fits
    plate = scene.data.xpos[scene.model.body("white_plate").id][:2].copy()
    monkeypatch.setattr(perturb_module, "OBJECT_AREA_LOW", plate)
    monkeypatch.setattr(perturb_module, "OBJECT_AREA_HIGH", plate)
    before, events_before = _snapshot(scene), list(scene.events)
    ev = apply_perturbation(scene, kind, [(10, kind)], 0)
    assert ev.kind == kind and "no" in ev.detail["skipped"] and "on the table" in ev.detail["skipped"]
    after = _snapshot(scene)
    assert np.array_equal(after["qpos"], before["qpos"]) and scene.events == events_before
    with pytest.raises(PerturbationSkipped):  # called directly, the perturbation still says it could not strike
        perturb_module.perturb(scene, kind)


def test_distractor_events_beyond_the_distractors_are_skipped(scene):
    schedule = [(10 + i, "distractors") for i in range(len(DISTRACTORS) + 1)]
    events = [apply_perturbation(scene, kind, schedule, i) for i, (_, kind) in enumerate(schedule)]
    assert sum(len(e.detail.get("objects", [])) for e in events) == len(DISTRACTORS)
    assert "already on the table" in events[-1].detail["skipped"]
