"""Episodes that move: export on one replica, import on another, the same future (service core level).

Two cores with two separately built policies of one checkpoint (random weights of seed 0 on both),
so nothing is shared but the weights.
"""

import copy

import numpy as np
import pytest

from palm_client import codec
from palm_client.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    Unavailable,
)
from palm_server.config import ServerConfig
from palm_server.core import PolicyCore
from palm_server.handover import export_episode, import_episode

# a low threshold and a dwell so the tracker advances (and switches instruction) within 20 Acts
CONFIG = dict(progress_threshold=0.3, min_subtask_steps=3)
SUBTASKS = ["pick the pineapple", "place it on the plate", "pick the grape", "place it in the bowl"]


@pytest.fixture(scope="module")
def policy_b():
    from palm.policy import PALMPolicy

    return PALMPolicy.random_init("tiny", device="cpu", dtype="fp32", seed=0)


@pytest.fixture
def cores(policy, policy_b):
    a = PolicyCore(policy, ServerConfig(**CONFIG))
    b = PolicyCore(policy_b, ServerConfig(**CONFIG))
    a.set_replica_id("a")
    b.set_replica_id("b")
    yield a, b
    a.close(5)
    b.close(5)


def _act(core, episode_id, seq, obs):
    images, state = obs
    request = {"episode_id": episode_id, "seq": seq, "observation": {
        "images": [codec.encode_image(cam, img) for cam, img in images.items()],
        "state": codec.encode_tensor(state)}}
    return core.act(request).result(30)


def _essence(r):
    return (codec.decode_tensor(r["actions"], "a").tobytes(), codec.decode_tensor(r["progress"], "p").tobytes(),
            r["stage"], r["subtask_index"], r["subtask_instruction"], r["subtask_done"], r["episode_done"])


def _reset(core):
    return core.reset({"instruction": "sort the fruit", "subtasks": SUBTASKS, "seed": 7}).result(30)["episode_id"]


def test_moved_episode_has_the_future_it_would_have_had(cores, make_obs):
    a, b = cores
    obs = [make_obs(100 + i) for i in range(20)]
    alone = _reset(a)
    assert alone.startswith("a.")
    reference = [_essence(_act(a, alone, i, obs[i])) for i in range(20)]
    assert reference[19][3] > 0, "the tracker should have advanced at least once in 20 Acts"

    moving = _reset(a)
    first = [_essence(_act(a, moving, i, obs[i])) for i in range(10)]
    exported = export_episode(a, {"episode_id": moving, "close": True}).result(30)
    with pytest.raises(NotFound, match="moved"):
        a.store.get(moving)
    answer = import_episode(b, exported).result(30)
    assert answer == {"episode_id": moving, "replica_id": "b", "last_seq": 9, "steps": 10}
    # the stored reply travels: a retried last seq is answered from it on the new replica
    assert _essence(_act(b, moving, 9, obs[9])) == first[9]
    rest = [_essence(_act(b, moving, i, obs[i])) for i in range(10, 20)]
    assert first + rest == reference
    assert b.end_episode({"episode_id": moving}).result(5)["steps"] == 20


def test_a_snapshot_leaves_the_episode_open_and_unchanged(cores, make_obs):
    a, b = cores
    ep = _reset(a)
    _act(a, ep, 0, make_obs(1))
    snap = export_episode(a, {"episode_id": ep}).result(30)
    assert snap["step_index"] == 1 and snap["last_seq"] == 0
    assert codec.decode_tensor(snap["frames"], "frames").shape[0] == 1
    _act(a, ep, 1, make_obs(2))  # still open on a
    import_episode(b, snap).result(30)
    assert b.store.get(ep).last_seq == 0


def test_bad_and_foreign_exports_are_refused(cores, make_obs):
    a, b = cores
    ep = _reset(a)
    _act(a, ep, 0, make_obs(1))
    good = export_episode(a, {"episode_id": ep}).result(30)

    with pytest.raises(FailedPrecondition, match="checkpoint_hash"):
        import_episode(b, {**good, "checkpoint_hash": "sha256-of-another"}).result(5)
    with pytest.raises(FailedPrecondition, match="already open"):
        import_episode(a, good).result(5)

    bad = copy.deepcopy(good)
    frames = codec.decode_tensor(good["frames"], "f")
    bad["frames"] = codec.encode_tensor(np.zeros((frames.shape[0], 3, 5), np.float32))
    with pytest.raises(InvalidArgument, match=r"frames: expected \(0\.\.7"):
        import_episode(b, bad).result(30)
    with pytest.raises(InvalidArgument, match="states"):
        import_episode(b, {**good, "states": codec.encode_tensor(np.full((1, 7), np.nan, np.float32))}).result(30)
    with pytest.raises(InvalidArgument, match="tracker.index"):
        import_episode(b, {**good, "tracker": {**good["tracker"], "index": 99}}).result(5)
    with pytest.raises(InvalidArgument, match="tracker.bogus"):
        import_episode(b, {**good, "tracker": {**good["tracker"], "bogus": 1}}).result(5)
    assert good["tracker"]["done_confirm_acts"] >= 1  # the rule the episode was opened with travels with it
    for name, value in (("done_confirm_acts", -1), ("done_confirm_acts", 101), ("confirm_acts", 101)):
        with pytest.raises(InvalidArgument, match=f"tracker.{name}"):
            import_episode(b, {**good, "tracker": {**good["tracker"], name: value}}).result(5)
    with pytest.raises(InvalidArgument, match="last_response"):
        import_episode(b, {**good, "last_seq": 5}).result(5)
    assert b.store.occupied() == 0, "a refused import leaves nothing behind"

    # the refusals left b usable: the good export still imports
    import_episode(b, good).result(30)


def test_export_needs_an_open_idle_episode(cores):
    a, _ = cores
    with pytest.raises(NotFound):
        export_episode(a, {"episode_id": "a.nope"}).result(5)


def test_draining_refuses_new_episodes_and_serves_the_open_ones(cores, make_obs):
    a, b = cores
    ep = _reset(a)
    snap = export_episode(a, {"episode_id": ep}).result(30)
    a.drain()
    assert a.load()["draining"] and not a.drained()
    with pytest.raises(Unavailable, match="UNAVAILABLE: draining"):
        a.reset({"instruction": "one more"}).result(5)
    _act(a, ep, 0, make_obs(3))
    a.end_episode({"episode_id": ep}).result(5)
    assert a.drained()
    b.drain()
    with pytest.raises(Unavailable, match="UNAVAILABLE: draining"):
        import_episode(b, snap).result(5)


# ---------------------------------------------------------------- on the wire (gRPC and ZeroMQ)

def test_every_tracker_field_travels_in_the_proto():
    import dataclasses

    from palm_client.proto.palm.v1 import policy_pb2 as pb
    from palm_server.episodes import SubtaskTracker

    assert {f.name for f in dataclasses.fields(SubtaskTracker)} == set(pb.SubtaskTrackerState.DESCRIPTOR.fields_by_name)


@pytest.mark.parametrize("scheme", ["grpc", "zmq"])
def test_export_import_over_the_wire_keeps_the_future_and_the_owner(policy, policy_b, make_obs, scheme, tmp_path):
    from palm_client import PolicyClient, errors
    from palm_server.testing import running_server

    tokens = tmp_path / "tokens"
    tokens.write_text("token-a\ntoken-b\n")
    common = dict(auth_token_file=str(tokens), ws_port=0, **CONFIG)
    with running_server(policy, replica_id="a", **common) as a, running_server(policy_b, replica_id="b", **common) as b:
        ca, cb = (PolicyClient.connect(s.urls[scheme], token="token-a") for s in (a, b))
        intruder = PolicyClient.connect(b.urls[scheme], token="token-b")
        assert ca.metadata["replica_id"] == "a"
        obs = [make_obs(300 + i) for i in range(6)]
        ref = ca.reset("sort the fruit", subtasks=SUBTASKS, seed=3)
        want = [ref.act(*o).actions.tobytes() for o in obs]
        ep = ca.reset("sort the fruit", subtasks=SUBTASKS, seed=3)
        assert ep.replica_id == "a" and ep.episode_id.startswith("a.")
        got = [ep.act(*o).actions.tobytes() for o in obs[:3]]
        exported = ca._call("ExportEpisode", {"episode_id": ep.episode_id, "close": True})
        assert exported["owner"].startswith("token-") and exported["last_seq"] == 2
        with pytest.raises(errors.PermissionDenied):
            intruder._call("ImportEpisode", exported)
        with pytest.raises(errors.FailedPrecondition, match="checkpoint_hash"):
            cb._call("ImportEpisode", {**exported, "checkpoint_hash": "another"})
        moved = cb._call("ImportEpisode", exported)
        assert moved["replica_id"] == "b" and moved["last_seq"] == 2
        ep.client, ep.replica_id = cb, moved["replica_id"]
        got += [ep.act(*o).actions.tobytes() for o in obs[3:]]
        assert got == want
        with pytest.raises(errors.NotFound):  # the other credential cannot see it either
            intruder._call("ExportEpisode", {"episode_id": ep.episode_id})
        load = cb._call("GetLoad", {})
        assert load == {"replica_id": "b", "open_episodes": 1, "max_episodes": 64, "queue_depth": 0,
                        "draining": False, "serving": True}
        for c in (ca, cb, intruder):
            c.close()
