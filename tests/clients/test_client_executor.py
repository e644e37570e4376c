"""ChunkExecutor against a real server: chunk and step replanning, temporal ensembling, run()."""

import contextlib

import numpy as np
import pytest

from palm_client import ChunkExecutor, PolicyClient


@pytest.fixture(scope="module")
def policy():
    import torch

    torch.set_num_threads(1)
    from palm.policy import PALMPolicy

    return PALMPolicy.random_init("tiny", seed=0)


@pytest.fixture(scope="module")
def client(policy):
    from palm_server.testing import running_server

    with running_server(policy, ws_port=0) as srv:
        with PolicyClient.connect(srv.urls["zmq"]) as c:
            yield c


@contextlib.contextmanager
def _client_of_a_model_with_stride(stride: int, history: int | None = None):
    """A server whose model was trained with observations `stride` ticks apart (Metadata.history_stride),
    on windows of `history` observations (the preset's when None)."""
    from palm.config import preset
    from palm.policy import PALMPolicy
    from palm_server.testing import running_server

    update = {"history_stride": stride} if history is None else {"history_stride": stride, "history": history}
    policy = PALMPolicy.random_init("tiny", seed=0, config=preset("tiny").model_copy(update=update))
    with running_server(policy, ws_port=0) as srv, PolicyClient.connect(srv.urls["zmq"]) as c:
        yield c


@pytest.fixture(scope="module")
def client_stride1():
    """replan='step' is allowed for a model trained on consecutive ticks."""
    with _client_of_a_model_with_stride(1) as c:
        yield c


def _obs(i):
    rng = np.random.default_rng(i)
    return ({"base": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8),
             "wrist": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)}, rng.normal(0, 0.1, 7))


def test_replan_every_chunk_plays_each_chunk_in_order(client):
    ex = ChunkExecutor(client.reset("put the pineapple on the white plate", seed=1), replan="chunk")
    chunks, played = [], []
    for tick in range(7):
        played.append(ex.step(*_obs(tick)))
        if tick % 3 == 0:
            chunks.append(ex.last.actions)
    assert ex.acts == 3 and ex.episode.seq == 3
    expected = np.concatenate(chunks)[:7]
    np.testing.assert_array_equal(np.stack(played), expected)
    assert ex.control_hz == client.metadata["control_hz"]


def test_chunk_replanning_follows_the_models_history_stride():
    with _client_of_a_model_with_stride(2) as c:
        assert c.metadata["history_stride"] == 2
        ex = ChunkExecutor(c.reset("put the grape in the white bowl", seed=4), replan="chunk")
        chunks, played = [], []
        for tick in range(6):
            played.append(ex.step(*_obs(tick)))
            if tick % 2 == 0:
                chunks.append(ex.last.actions)
        assert ex.acts == 3  # one Act (one history observation) every 2 ticks, as in training
        np.testing.assert_array_equal(np.stack(played), np.concatenate([a[:2] for a in chunks]))


def test_step_replanning_is_refused_for_a_strided_model(client):
    assert client.metadata["history_stride"] == 3
    with pytest.raises(ValueError, match="history_stride"):
        ChunkExecutor(client.reset("put the grape in the white bowl", seed=2), replan="step")


def test_step_replanning_is_allowed_for_a_one_observation_window_whatever_its_stride():
    """With history 1 the window holds no spacing to keep (configs/fruit-tiny-cnn-dagger.yaml: history 1, stride 3)."""
    with _client_of_a_model_with_stride(3, history=1) as c:
        assert (c.metadata["history"], c.metadata["history_stride"]) == (1, 3)
        ex = ChunkExecutor(c.reset("put the grape in the white bowl", seed=2), replan="step")
        played = [ex.step(*_obs(tick)) for tick in range(3)]
        assert ex.acts == 3  # one Act per tick
        np.testing.assert_array_equal(played[-1], ex.last.actions[0])


def test_replan_every_step_plays_the_newest_first_action(client_stride1):
    client = client_stride1
    ex = ChunkExecutor(client.reset("put the grape in the white bowl", seed=2), replan="step")
    for tick in range(4):
        a = ex.step(*_obs(tick))
        np.testing.assert_array_equal(a, ex.last.actions[0])
    assert ex.acts == 4


def test_temporal_ensembling_averages_overlapping_chunks(client_stride1):
    client = client_stride1
    decay = 0.7
    ex = ChunkExecutor(client.reset("put the orange in the blue bowl", seed=3), replan="step", ensemble=True,
                       ensemble_decay=decay)
    chunks = []
    for tick in range(5):
        a = ex.step(*_obs(tick))
        chunks.append(ex.last.actions)
        preds = [chunks[s][tick - s] for s in range(max(0, tick - 2), tick + 1)]  # oldest first
        w = np.exp(-decay * np.arange(len(preds)))
        np.testing.assert_allclose(a, (np.stack(preds) * w[:, None]).sum(0) / w.sum(), rtol=1e-5, atol=1e-6)
    assert not np.allclose(a, chunks[-1][0])  # it really mixes


def test_run_at_the_control_rate_and_stop_when_done(policy):
    from palm_server.testing import running_server

    with running_server(policy, progress_threshold=0.0, min_subtask_steps=1, progress_confirm_acts=1, ws_port=0) as srv:
        with PolicyClient.connect(srv.urls["grpc"]) as c:
            applied = []
            ex = ChunkExecutor(c.reset("put the fruits away", num_subtasks=2), control_hz=200)
            summary = ex.run(lambda: _obs(len(applied)), applied.append, max_ticks=50)
            assert summary.episode_done and summary.acts == 2 and summary.ticks == 4 == len(applied)
            ex2 = ChunkExecutor(c.reset("put the fruits away", num_subtasks=30), control_hz=500)
            summary = ex2.run(lambda: _obs(0), lambda a: None, max_ticks=6, realtime=False)
            assert (summary.ticks, summary.acts, summary.episode_done) == (6, 2, False)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="replan: expected 'chunk' or 'step'"):
        ChunkExecutor(None, replan="sometimes")
    with pytest.raises(ValueError, match="ensemble_decay"):
        ChunkExecutor(None, ensemble_decay=-1)


def test_the_executor_says_where_it_is_in_the_chunk():
    """offset: the returned action's place in the newest chunk; progress: the server's for that step."""
    from types import SimpleNamespace

    from palm_client import ChunkExecutor

    class Episode:
        client = SimpleNamespace(metadata={"chunk": 3, "history_stride": 3, "control_hz": 10.0})

        def __init__(self):
            self.acts = 0

        def act(self, images, state):
            self.acts += 1
            return SimpleNamespace(actions=np.zeros((3, 7)), progress=np.array([0.1, 0.2, 0.3]) + self.acts,
                                   episode_done=False)

    ex = ChunkExecutor(Episode())
    assert ex.progress is None
    seen = []
    for _ in range(6):
        ex.step({}, np.zeros(7))
        seen.append((ex.offset, round(ex.progress, 3)))
    assert seen == [(0, 1.1), (1, 1.2), (2, 1.3), (0, 2.1), (1, 2.2), (2, 2.3)]
