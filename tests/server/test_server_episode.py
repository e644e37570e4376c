"""A full episode over real loopback sockets, retries, subtask tracking, metrics, websocket."""

import urllib.request

import numpy as np
import pytest

from palm_client import PolicyClient, errors
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_server.testing import running_server

TRANSPORTS = ["grpc", "zmq"]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_full_episode_reset_20_acts_end(server, make_obs, transport):
    client = PolicyClient.connect(server.urls[transport])
    meta = client.metadata
    assert meta["protocol_version"] == "palm.v1" and meta["chunk"] == 3 and meta["history"] == 7
    assert [c["name"] for c in meta["cameras"]] == ["base", "wrist"]
    assert meta["progress_threshold"] == pytest.approx(0.9)
    ep = client.reset("put the pineapple on the white plate", seed=7)
    assert ep.subtask_count == 1 and ep.seed == 7
    done_at = None
    for step in range(20):
        images, state = make_obs(step)
        r = ep.act(images, state)
        assert r.episode_id == ep.episode_id and r.seq == step
        assert r.actions.shape == (3, 7) and r.actions.dtype == np.float32
        assert r.progress.shape == (3,) and np.all((r.progress >= 0) & (r.progress <= 1))
        assert np.all(np.isfinite(r.actions))
        assert set(r.timings_ms) == {"queue", "decode", "encode", "backbone", "sampling", "total", "batch_size"}
        assert r.timings_ms["total"] >= r.timings_ms["sampling"] > 0
        assert r.rtt_ms > 0
        assert r.subtask_count == 1
        if r.subtask_done:
            assert done_at is None and r.episode_done and r.progress[0] >= 0.9
            done_at = step
        assert r.episode_done == (done_at is not None)
    assert ep.end() == 20
    with pytest.raises(errors.NotFound, match="ended by EndEpisode"):
        ep.act(*make_obs(0))
    client.close()


def test_transports_agree_and_rerun_is_identical(server, make_obs):
    """Same seed, same observations: gRPC and ZeroMQ give the same actions (noise is seeded)."""
    runs = []
    for transport in TRANSPORTS + ["grpc"]:
        with PolicyClient.connect(server.urls[transport]) as client:
            ep = client.reset("put the grape in the white bowl", seed=11)
            runs.append(np.stack([ep.act(*make_obs(i)).actions for i in range(4)]))
            ep.end()
    np.testing.assert_array_equal(runs[0], runs[2])
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-6)


def test_jpeg_and_png_and_resizing(server, make_obs):
    images, state = make_obs(0)
    big = {k: np.repeat(np.repeat(v, 3, 0), 3, 1) for k, v in images.items()}  # 384x384: the client resizes
    for encoding in ("jpeg", "png"):
        with PolicyClient.connect(server.urls["zmq"], encoding=encoding) as client:
            ep = client.reset("put the orange in the blue bowl", seed=1)
            assert ep.act(big, state).actions.shape == (3, 7)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_retry_with_same_seq_returns_identical_response(server, make_obs, transport):
    client = PolicyClient.connect(server.urls[transport])
    ep = client.reset("put the pineapple on the white plate", seed=3)
    request = {"episode_id": ep.episode_id, "seq": 0, "observation": client.encode_observation(*make_obs(0))}
    first = client.transport.call("Act", request, 10.0)
    again = client.transport.call("Act", request, 10.0)
    assert again == first  # timings included: the stored response, not a second model step
    if transport == "grpc":
        from palm_client import wire

        assert wire.from_dict(first, pb.ActResponse).SerializeToString() == \
            wire.from_dict(again, pb.ActResponse).SerializeToString()
    # a new observation under the same seq is still answered from the store
    other = dict(request, observation=client.encode_observation(*make_obs(5)))
    assert client.transport.call("Act", other, 10.0) == first
    assert ep.end() == 1
    client.close()


def test_client_timeout_retries_with_same_seq(policy, make_obs):
    """The model is slower than the client's timeout: the client re-sends the same seq until the
    stored answer comes back, and the model steps once."""
    with running_server(policy, max_wait_ms=300) as server:
        for transport in TRANSPORTS:
            client = PolicyClient.connect(server.urls[transport], retries=100)
            ep = client.reset("put the pineapple on the white plate", seed=3)
            idle = client.reset("a second open episode makes the batcher wait max_wait_ms")
            client.timeout_s = 0.05  # only the Acts race the model (connect and Reset may be slow on a busy machine)
            r = ep.act(*make_obs(0))
            assert r.seq == 0 and client.retried >= 1
            assert ep.act(*make_obs(1)).seq == 1
            client.timeout_s = 10.0
            assert ep.end() == 2 and idle.end() == 0
            client.close()


def test_subtasks_switch_and_episode_done(policy, make_obs):
    """phi = 0 completes a subtask on every Act: instructions switch in order, then the episode is done."""
    subtasks = ["pick up the pineapple", "place it on the white plate", "pick up the grape"]
    with running_server(policy, progress_threshold=0.0, min_subtask_steps=1, progress_confirm_acts=1) as server:
        client = PolicyClient.connect(server.urls["grpc"])
        assert client.metadata["instruction_mode"] == "subtask"
        ep = client.reset("put the fruits away", subtasks=subtasks, seed=0)
        assert ep.subtask_count == 3 and ep.subtask_instruction == subtasks[0]
        seen = []
        for i in range(3):
            r = ep.act(*make_obs(i))
            seen.append((r.subtask_index, r.subtask_instruction, r.subtask_done, r.episode_done))
            state = server.core.store.get(ep.episode_id).policy_state
            if i < 2:
                assert state.instruction == subtasks[i + 1]  # the policy was switched
        assert seen == [(1, subtasks[1], True, False), (2, subtasks[2], True, False), (3, "", True, True)]
        r = ep.act(*make_obs(3))  # still served after the end; the flag stays, nothing completes twice
        assert (r.subtask_index, r.subtask_done, r.episode_done) == (3, False, True)
        # one instruction covering several subtasks
        ep2 = client.reset("put the fruits away", num_subtasks=2)
        assert [ep2.act(*make_obs(i)).episode_done for i in range(2)] == [False, True]
        assert ep2.last.subtask_instruction == ""


def test_a_whole_task_model_keeps_its_instruction_while_the_subtasks_are_counted(policy, make_obs):
    """A model trained on the whole-task instruction (instruction_mode "task") is never switched to a subtask's
    text: Reset's subtasks set the count, the progress completes them in order, the last ends the episode."""
    import copy
    import dataclasses

    subtasks = ["pick up the pineapple", "place it on the white plate"]
    task = copy.copy(policy)
    task.spec = dataclasses.replace(policy.spec, instruction_mode="task")
    with running_server(task, progress_threshold=0.0, min_subtask_steps=1, progress_confirm_acts=1) as server:
        for url in (server.urls["grpc"], server.urls["zmq"]):
            client = PolicyClient.connect(url)
            assert client.metadata["instruction_mode"] == "task"
            ep = client.reset("put the pineapple on the plate", subtasks=subtasks, seed=0)
            assert (ep.subtask_count, ep.subtask_instruction) == (2, "put the pineapple on the plate")
            replies = [ep.act(*make_obs(i)) for i in range(2)]
            assert [(r.subtask_index, r.episode_done) for r in replies] == [(1, False), (2, True)]
            assert replies[0].subtask_instruction == "put the pineapple on the plate"
            assert server.core.store.get(ep.episode_id).policy_state.instruction == "put the pineapple on the plate"


def test_the_checkpoint_carries_its_switch_rule(policy, make_obs):
    """palm-serve applies the checkpoint's own switch rule (its config's `switch`) unless a flag says otherwise."""
    import copy
    import dataclasses

    rule = {"progress_threshold": 0.0, "progress_confirm_acts": 1, "min_subtask_steps": 1}
    own = copy.copy(policy)
    own.spec = dataclasses.replace(policy.spec, switch=rule)
    subtasks = ["pick up the pineapple", "place it on the white plate"]
    with running_server(own) as server:
        client = PolicyClient.connect(server.urls["zmq"])
        assert {k: client.metadata[k] for k in rule} == rule
        ep = client.reset("put the pineapple away", subtasks=subtasks, seed=0)
        assert [ep.act(*make_obs(i)).subtask_index for i in range(2)] == [1, 2]  # phi 0: every Act completes one
    with running_server(own, progress_confirm_acts=2) as server:  # the flag wins over the checkpoint
        client = PolicyClient.connect(server.urls["grpc"])
        assert (client.metadata["progress_confirm_acts"], client.metadata["min_subtask_steps"]) == (2, 1)
        ep = client.reset("put the pineapple away", subtasks=subtasks, seed=0)
        assert [ep.act(*make_obs(i)).subtask_index for i in range(4)] == [0, 1, 1, 2]
    # the last subtask, which ends the episode, confirms on its own count: the checkpoint's, then the flag's
    own.spec = dataclasses.replace(policy.spec, switch={**rule, "done_confirm_acts": 3})
    for flags, confirm in (({}, 3), ({"done_confirm_acts": 2}, 2)):
        with running_server(own, **flags) as server:
            client = PolicyClient.connect(server.urls["zmq"])
            assert client.metadata["done_confirm_acts"] == confirm
            ep = client.reset("put the pineapple away", subtasks=subtasks, seed=0)
            replies = [ep.act(*make_obs(i)) for i in range(1 + confirm)]
            assert [r.subtask_index for r in replies] == [1] * confirm + [2]
            assert [r.episode_done for r in replies] == [False] * confirm + [True]
    own.spec = dataclasses.replace(policy.spec, switch=rule)  # a checkpoint without it: as every other subtask
    with running_server(own) as server:
        assert PolicyClient.connect(server.urls["grpc"]).metadata["done_confirm_acts"] == 1


def test_stall_rule_samples_a_long_open_subtask_with_its_own_noise(policy, make_obs):
    """--stall-acts N: from a subtask's (N+1)-th Act until it completes, the chunk is sampled with
    --stall-noise-scale; the Acts before, and those of the next subtask, as without the rule."""
    subtasks = ["pick up the pineapple", "place it on the white plate"]
    rule = {"progress_threshold": 0.0, "progress_confirm_acts": 1, "min_subtask_steps": 3}  # each subtask: 3 Acts

    def chunks(**flags):
        with running_server(policy, **rule, **flags) as server:
            for url in (server.urls["grpc"], server.urls["zmq"]):  # Metadata reports the rule that applies, on both
                meta = PolicyClient.connect(url).metadata
                assert (meta["stall_acts"], meta["stall_noise_scale"]) == (flags.get("stall_acts", 0),
                                                                           flags.get("stall_noise_scale", 1.0))
            ep = PolicyClient.connect(server.urls["zmq"]).reset("put the pineapple away", subtasks=subtasks, seed=4)
            replies = [ep.act(*make_obs(i)) for i in range(5)]
        assert [r.subtask_index for r in replies] == [0, 0, 1, 1, 1]
        return [r.actions for r in replies]

    plain = chunks()
    assert policy.cfg.dit.sample_noise_scale == 1.0  # the random model samples at 1; the stalled Acts at 0
    stalled = chunks(stall_acts=2, stall_noise_scale=0.0)
    same = [np.array_equal(a, b) for a, b in zip(plain, stalled)]
    assert same == [True, True, False, True, True]  # the third Act of subtask 0 (2 Acts in it) was the stalled one
    assert all(np.array_equal(a, b) for a, b in zip(chunks(stall_acts=0, stall_noise_scale=0.0), plain))  # 0: off


def test_metrics_endpoint(policy, make_obs):
    with running_server(policy, metrics_port=-1) as server:
        client = PolicyClient.connect(server.urls["zmq"])
        ep = client.reset("put the pineapple on the white plate")
        ep.act(*make_obs(0))
        with pytest.raises(errors.NotFound):
            client.transport.call("Act", {"episode_id": "nope", "seq": 0}, 5.0)
        client.reset("a short one").end()
        text = urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics", timeout=5).read().decode()
    for needle in ('palm_act_stage_ms_bucket{le="1000.0",stage="backbone"}', "palm_batch_size_count 1.0",
                   'palm_episodes_closed_total{reason="ended"}',
                   "palm_queue_depth", "palm_active_episodes 1.0",
                   'palm_errors_total{code="NOT_FOUND",method="Act"} 1.0',
                   'palm_requests_total{method="Act",transport="zmq"} 2.0'):
        assert needle in text, needle


def test_openpi_websocket_protocol(server, make_obs):
    """openpi-client's wire format: metadata first, then observation -> action dicts."""
    from websockets.sync.client import connect

    from palm_server.ws_transport import packb, unpackb

    images, state = make_obs(0)
    with connect(f"ws://127.0.0.1:{server.ws_port}", compression=None, max_size=None) as ws:
        meta = unpackb(ws.recv())
        assert meta["protocol_version"] == "palm.v1"
        obs = {"images": images, "state": state, "prompt": "put the pineapple on the white plate", "seed": 5}
        first = unpackb(ws.recv() if ws.send(packb(obs)) is None else None)
        assert first["actions"].shape == (3, 7) and first["actions"].dtype == np.float32 and first["seq"] == 0
        assert "infer_ms" in first["server_timing"]
        ws.send(packb(dict(obs, state=np.zeros(6, np.float32))))
        err = ws.recv()
        assert isinstance(err, str) and err.startswith("INVALID_ARGUMENT: observation.state")
        ws.send(packb(obs))
        assert unpackb(ws.recv())["seq"] == 1
    # the same episode over gRPC gives the same first chunk
    with PolicyClient.connect(server.urls["grpc"]) as client:
        ep = client.reset("put the pineapple on the white plate", seed=5)
        np.testing.assert_allclose(ep.act(images, state).actions, first["actions"], atol=1e-6)
