"""The service core: validation, episodes, ordering and batching. It knows nothing of transports.

Requests and responses are the transport-neutral dicts of `palm_client.wire` (the proto's field
names). Every public method returns a `Future` that resolves to the response dict or fails with a
`palm_client.errors.PolicyError`, so a transport only converts and forwards.

Per-episode order of Acts: `seq` must grow; repeating the last answered `seq` returns the stored
response without stepping the model (a safe retry); repeating the `seq` in flight waits for that
same answer; a smaller `seq` or a different one while another is in flight is FAILED_PRECONDITION.
An Act that fails validation does not consume its `seq`, nor does one whose model output is not
finite (INTERNAL; the tracker does not move).

Credentials: every call carries the caller's `credential` (from `palm_server.auth`, `anonymous`
without tokens); an episode belongs to the credential that opened it and is NOT_FOUND to any other.
Fair share: at most `max_inflight_per_credential` Acts of one credential are queued or running.
Shutdown: `begin_shutdown()` makes every new Reset and Act UNAVAILABLE while the accepted ones finish.
"""

from __future__ import annotations

import logging
import random
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from palm_client import codec
from palm_client.errors import (FailedPrecondition, Internal, InvalidArgument, PolicyError, ResourceExhausted,
                                Unavailable, clipped, shown)
from palm.config import SwitchConfig
from palm_server import __version__
from palm_server.batcher import Job, MicroBatcher
from palm_server.config import ServerConfig
from palm_server.episodes import ANONYMOUS, Episode, EpisodeStore, SubtaskTracker
from palm_server.metrics import ServerMetrics

PROTOCOL_VERSION = "palm.v1"
log = logging.getLogger("palm_server")


def _failed(err: BaseException) -> Future:
    fut: Future = Future()
    fut.set_exception(err)
    return fut


def _done(value) -> Future:
    fut: Future = Future()
    fut.set_result(value)
    return fut


@dataclass
class _ActWork:
    episode: Episode
    seq: int
    images: dict[str, np.ndarray]
    state: np.ndarray
    received: float
    decode_ms: float


class PolicyCore:
    """Owns the policy (any object with the `palm.policy` API), the episodes and the model worker."""

    def __init__(self, policy, config: ServerConfig | None = None, metrics: ServerMetrics | None = None):
        self.policy = policy
        self.config = config or ServerConfig()
        self.metrics = metrics or ServerMetrics()
        self.spec = policy.spec
        c = self.config
        self.store = EpisodeStore(c.max_episodes, c.episode_ttl_s, c.on_full, on_close=self._on_close,
                                  max_per_owner=c.max_episodes_per_credential)
        self.max_inflight_per_credential = c.max_inflight_per_credential or c.max_queue
        self._inflight: dict[str, int] = {}  # credential -> Acts queued or running; under store.lock
        self.batcher = MicroBatcher(self._run_batch, c.max_batch, c.max_wait_ms, c.max_queue, on_drop=self._on_drop,
                                    capacity=self.store.open_count)
        self.cameras = [(name, int(h), int(w)) for name, h, w in self.spec.cameras]
        self.ready = False
        self.replica_id = ""
        self.draining = False       # one replica of many: no new episodes (drain, SIGUSR1)
        self.shutting_down = False  # stopping: no new Resets or Acts at all (begin_shutdown, SIGTERM)
        self.state_min = np.asarray(self.spec.state_min or [-np.inf] * self.spec.state_dim, np.float64)
        self.state_max = np.asarray(self.spec.state_max or [np.inf] * self.spec.state_dim, np.float64)
        # the switch rule: palm-serve's flag where given, else the checkpoint's own (its config's `switch`)
        # (a field a hand-built PolicySpec.switch lacks takes SwitchConfig's default; a checkpoint's is always whole)
        own = {**SwitchConfig().model_dump(), **self.spec.switch}
        self.switch = {k: getattr(c, k) if getattr(c, k) is not None else v for k, v in own.items()}
        if self.switch.get("done_confirm_acts") is None:  # not set for this model: the episode ends as any subtask does
            self.switch["done_confirm_acts"] = c.done_confirm_acts or self.switch["progress_confirm_acts"]
        self.metadata = self._build_metadata()

    # ------------------------------------------------------------ lifecycle
    def warmup(self) -> None:
        """One throwaway batch on the model worker; the server reports SERVING after this."""
        t0 = time.perf_counter()
        self.batcher.call(self.policy.warmup).result()
        self.ready = True
        log.info("event=warmup ms=%.1f", (time.perf_counter() - t0) * 1000)
        log.info("event=switch_rule %s (flags: %s)", " ".join(f"{k}={v}" for k, v in self.switch.items()),
                 ",".join(k for k in self.switch if getattr(self.config, k) is not None) or "none, the checkpoint's")

    def begin_shutdown(self) -> None:
        """From now on every new Reset and Act is UNAVAILABLE; the accepted ones still finish."""
        self.ready = False
        self.shutting_down = True

    def busy(self) -> int:
        """Acts accepted and not yet answered."""
        with self.store.lock:
            return sum(self._inflight.values())

    def _check_serving(self) -> None:
        if self.shutting_down:
            raise Unavailable("server: shutting down, not accepting new requests; retry on another server "
                              "or after the restart")

    def close(self, timeout: float | None = None) -> None:
        """Finish the queued requests, then stop the model worker."""
        self.begin_shutdown()
        self.batcher.close(timeout)

    # ------------------------------------------------------------ one replica of many
    def set_replica_id(self, name: str) -> None:
        """Name this replica: server-chosen episode ids become `NAME.<random>`."""
        self.replica_id = name
        self.store.id_prefix = name + "."
        self.metadata = self._build_metadata()

    def drain(self) -> None:
        """Open no new episodes (Reset and import answer UNAVAILABLE "draining"); serve the open ones."""
        if not self.draining:
            self.draining = True
            log.info("event=drain replica=%s open=%d", self.replica_id, len(self.store))

    def drained(self) -> bool:
        """Draining, and every episode has ended or expired (the caller may stop the server)."""
        if not self.draining:
            return False
        self.store.sweep()
        return self.store.occupied() == 0

    def _refuse_if_draining(self) -> None:
        if self.draining:
            raise Unavailable(f"draining: replica {self.replica_id!r} opens no new episodes; open it on another "
                              "replica")

    def get_load(self, request: dict | None = None) -> Future:
        return _done(self.load())

    def load(self) -> dict[str, Any]:
        """What a router or the client pool needs to place a new episode; cheap (no model work)."""
        return {"replica_id": self.replica_id, "open_episodes": len(self.store),
                "max_episodes": int(self.config.max_episodes), "queue_depth": self.batcher.depth(),
                "draining": self.draining, "serving": self.ready and not self.draining}

    # ------------------------------------------------------------ GetMetadata
    def _build_metadata(self) -> dict[str, Any]:
        s, c = self.spec, self.config
        return {
            "protocol_version": PROTOCOL_VERSION, "server_version": __version__,
            "model_name": s.model_name, "preset": s.preset, "checkpoint_hash": s.checkpoint_hash,
            "cameras": [{"name": n, "height": h, "width": w, "channels": 3} for n, h, w in self.cameras],
            "image_encodings": list(codec.IMAGE_ENCODINGS),
            "state_names": list(s.state_names), "action_names": list(s.action_names),
            "state_dim": int(s.state_dim), "action_dim": int(s.action_dim), "chunk": int(s.chunk),
            "history": int(s.history), "control_hz": float(s.control_hz),
            "progress_threshold": float(self.switch["progress_threshold"]), "max_stages": int(s.max_stages),
            "max_batch": int(c.max_batch), "max_message_bytes": int(c.max_message_bytes),
            "max_instruction_chars": int(c.max_instruction_chars), "min_subtask_steps": int(self.switch["min_subtask_steps"]),
            "state_min": [float(v) for v in self.state_min], "state_max": [float(v) for v in self.state_max],
            "history_stride": int(s.history_stride), "progress_confirm_acts": int(self.switch["progress_confirm_acts"]),
            "done_confirm_acts": int(self.switch["done_confirm_acts"]),
            "stall_acts": int(self.switch["stall_acts"]), "stall_noise_scale": float(self.switch["stall_noise_scale"]),
            "replica_id": self.replica_id, "instruction_mode": s.instruction_mode,
        }

    def get_metadata(self, request: dict | None = None) -> Future:
        return _done(self.metadata)

    # ------------------------------------------------------------ Reset
    def _check_text(self, text: Any, field: str) -> str:
        limit = self.config.max_instruction_chars
        if not isinstance(text, str) or not text.strip():
            raise InvalidArgument(f"{field}: expected a non-empty instruction of at most {limit} characters, "
                                  f"got {shown(text)}")
        if len(text) > limit:
            raise InvalidArgument(f"{field}: expected at most {limit} characters (--max-instruction-chars), got {len(text)}")
        return text.strip()

    def reset(self, request: dict, credential: str = ANONYMOUS) -> Future:
        return self._observed(self._reset(request, credential), "Reset", request.get("episode_id") or "-")

    def _reset(self, request: dict, credential: str) -> Future:
        try:
            self._check_serving()
            self._refuse_if_draining()
            instruction = self._check_text(request.get("instruction", ""), "instruction")
            subtasks = [self._check_text(t, f"subtasks[{i}]") for i, t in enumerate(request.get("subtasks") or [])]
            if len(subtasks) > self.config.max_subtasks:
                raise InvalidArgument(f"subtasks: expected at most {self.config.max_subtasks}, got {len(subtasks)}")
            count = request.get("num_subtasks")
            if count is not None and subtasks and count != len(subtasks):
                raise InvalidArgument(f"num_subtasks: {count} contradicts the {len(subtasks)} subtasks given; "
                                      "omit it or make them agree")
            count = len(subtasks) or (count if count is not None else 1)
            if not 1 <= count <= self.config.max_subtasks:
                raise InvalidArgument(f"num_subtasks: expected 1..{self.config.max_subtasks}, got {count}")
            seed = request.get("seed")
            seed = random.getrandbits(63) if seed is None else int(seed)
            episode_id = self.store.reserve(request.get("episode_id"), credential)
        except PolicyError as err:
            return _failed(err)
        # a model trained on the whole-task instruction keeps it: the subtasks given are counted, never switched to
        switched = subtasks if self.spec.instruction_mode == "subtask" else []
        tracker = SubtaskTracker(count, self.switch["progress_threshold"], self.switch["min_subtask_steps"], switched,
                                 confirm_acts=self.switch["progress_confirm_acts"],
                                 done_confirm_acts=self.switch["done_confirm_acts"])
        first = tracker.instruction(instruction)
        out: Future = Future()

        def opened(f: Future) -> None:  # on the model worker, right after new_episode
            exc = f.exception()
            if exc is not None:
                self.store.release(episode_id, credential)
                out.set_exception(exc if isinstance(exc, PolicyError) else Internal(f"new_episode failed: {exc!r}"))
                return
            self.store.add(Episode(episode_id, f.result(), tracker, instruction, seed, last_used=self.store.clock(),
                                   owner=credential))
            self.metrics.active_episodes.set(len(self.store))
            log.info("event=reset episode=%s credential=%s seed=%d subtasks=%d instruction=%s", episode_id,
                     credential, seed, count, shown(first))
            out.set_result({"episode_id": episode_id, "seed": seed, "subtask_count": count,
                            "subtask_instruction": first, "metadata": self.metadata,
                            "replica_id": self.replica_id})

        try:
            self.batcher.call(lambda: self.policy.new_episode(first, seed)).add_done_callback(opened)
        except PolicyError as err:
            self.store.release(episode_id, credential)
            return _failed(err)
        return out

    # ------------------------------------------------------------ EndEpisode
    def end_episode(self, request: dict, credential: str = ANONYMOUS) -> Future:
        return self._observed(self._end_episode(request, credential), "EndEpisode", request.get("episode_id", ""))

    def _end_episode(self, request: dict, credential: str) -> Future:
        try:
            ep = self.store.remove(request.get("episode_id", ""), owner=credential)
        except PolicyError as err:
            return _failed(err)
        return _done({"episode_id": ep.episode_id, "steps": ep.steps})

    def _on_close(self, episode_id: str, kind: str, reason: str) -> None:
        self.metrics.active_episodes.set(len(self.store))
        self.metrics.episodes_closed.labels(kind).inc()
        log.info("event=close episode=%s reason=%r", episode_id, reason)

    # ------------------------------------------------------------ Act
    def act(self, request: dict, received: float | None = None, deadline: float | None = None,
            credential: str = ANONYMOUS) -> Future:
        """Queue one Act. `received` is the transport's perf_counter at receipt; `deadline` an optional
        absolute time.monotonic() after which the Act is dropped; the request's `deadline_ms` may shorten it."""
        received = time.perf_counter() if received is None else received
        episode_id, seq = request.get("episode_id", ""), int(request.get("seq", 0))
        return self._observed(self._act(request, episode_id, seq, received, deadline, credential), "Act", episode_id,
                              seq)

    def _act(self, request: dict, episode_id: str, seq: int, received: float, deadline: float | None,
             credential: str) -> Future:
        try:
            ep = self.store.get(episode_id, credential)
            with self.store.lock:
                if ep.last_response is not None and seq == ep.last_seq:
                    log.info("event=act_replay episode=%s seq=%d", episode_id, seq)
                    return _done(ep.last_response)
                if ep.inflight is not None:
                    if seq == ep.inflight_seq:
                        return ep.inflight
                    raise FailedPrecondition(f"seq: episode {episode_id!r} already has Act seq={ep.inflight_seq} in "
                                             f"flight; wait for its answer before sending seq={seq}")
                if seq < ep.last_seq:
                    raise FailedPrecondition(f"seq: expected > {ep.last_seq} (the last answered seq of episode "
                                             f"{episode_id!r}) or == {ep.last_seq} to replay it, got {seq}")
                self._check_serving()
                if self._inflight.get(credential, 0) >= self.max_inflight_per_credential:
                    raise ResourceExhausted(f"max_inflight_per_credential: this credential already has "
                                            f"{self.max_inflight_per_credential} Acts queued or running; wait for "
                                            "their answers (the operator sets --max-inflight-per-credential)")
                job = Job(payload=None)
                ep.inflight, ep.inflight_seq = job.future, seq
                self._inflight[credential] = self._inflight.get(credential, 0) + 1
        except PolicyError as err:
            return _failed(err)
        try:
            images, state = self._decode_observation(request.get("observation"))
            decode_ms = (time.perf_counter() - received) * 1000
            budget = request.get("deadline_ms")
            if budget is not None:
                mine = time.monotonic() + budget / 1000.0
                deadline = mine if deadline is None else min(deadline, mine)
            job.payload = _ActWork(ep, seq, images, state, received, decode_ms)
            job.deadline = deadline
            self.batcher.submit(job)
            self.metrics.queue_depth.set(self.batcher.depth())
        except PolicyError as err:
            self._finish(ep, job.future, None, err)
        except Exception as exc:  # noqa: BLE001 - a bug in decoding must not wedge the episode
            log.exception("decode failed episode=%s seq=%d", episode_id, seq)
            self._finish(ep, job.future, None, Internal(f"decoding the observation failed: {exc!r}"))
        return job.future

    def _decode_observation(self, obs: dict | None) -> tuple[dict[str, np.ndarray], np.ndarray]:
        if not obs:
            raise InvalidArgument("observation: required (images and state)")
        names = [n for n, _, _ in self.cameras]
        sizes = {n: (h, w) for n, h, w in self.cameras}
        images: dict[str, np.ndarray] = {}
        for i, rec in enumerate(obs.get("images") or []):
            cam = rec.get("camera", "")
            if cam not in sizes:
                raise InvalidArgument(f"observation.images[{i}].camera: unknown camera {cam!r}; expected one of {names}")
            if cam in images:
                raise InvalidArgument(f"observation.images[{i}].camera: camera {cam!r} appears twice")
            images[cam] = codec.decode_image(rec, *sizes[cam], field=f'observation.images["{cam}"]')
        missing = [n for n in names if n not in images]
        if missing:
            raise InvalidArgument(f"observation.images: missing camera {missing[0]!r}; expected one image per camera "
                                  f"in {names}")
        if not obs.get("state"):
            raise InvalidArgument(f"observation.state: required, expected ({self.spec.state_dim},) float32")
        state = codec.decode_tensor(obs["state"], "observation.state")
        want = f"expected ({self.spec.state_dim},) float32"
        if state.shape != (self.spec.state_dim,) or state.dtype.kind != "f":
            raise InvalidArgument(f"observation.state: {want}, got {tuple(state.shape)} {state.dtype.name}")
        bad = np.flatnonzero(~np.isfinite(state) | (state < self.state_min) | (state > self.state_max))
        if bad.size:
            i = int(bad[0])
            field = f"observation.state[{i}] ({self.spec.state_names[i]})"
            if not np.isfinite(state[i]):
                raise InvalidArgument(f"{field}: expected a finite value, got {state[i]}")
            raise InvalidArgument(f"{field}: expected a value in [{self.state_min[i]:.6g}, {self.state_max[i]:.6g}] "
                                  f"(Metadata.state_min/state_max), got {float(state[i]):.6g}")
        return images, state.astype(np.float32)

    def _run_batch(self, jobs: list[Job]) -> None:
        """On the model worker: one step_batch, then tracker updates and the responses."""
        works: list[_ActWork] = [j.payload for j in jobs]
        self.metrics.batch_size.observe(len(jobs))
        marks = [self.policy.mark(w.episode.policy_state) for w in works]
        for w in works:
            self.policy.set_episode_noise_scale(w.episode.policy_state, self._stall_noise_scale(w.episode.tracker))
        results = self.policy.step_batch([w.episode.policy_state for w in works], [w.images for w in works],
                                         [w.state for w in works])
        if len(results) != len(works):
            raise Internal(f"policy.step_batch returned {len(results)} results for {len(works)} requests")
        answered = []  # (episode_id, seq, subtask index, count, progress, timings, subtask_done) per answer
        for job, work, res, mark in zip(jobs, works, results, marks):
            ep = work.episode
            if not (np.isfinite(res.actions).all() and np.isfinite(res.progress).all()):
                self.policy.rewind(ep.policy_state, mark)  # the bad observation leaves the history too
                log.error("event=nonfinite_output episode=%s seq=%d (the tracker does not move)", ep.episode_id,
                          work.seq)
                self._finish(ep, job.future, None, Internal(
                    "model: the policy produced non-finite actions or progress for this observation; the step "
                    "was not counted (retry, or Reset the episode)"))
                continue
            upd = ep.tracker.update(res.progress)
            if upd.new_instruction is not None:
                self.policy.set_instruction(ep.policy_state, upd.new_instruction)
            t = res.timings_ms
            timings = {"queue_ms": (job.started - job.enqueued) * 1000, "decode_ms": work.decode_ms,
                       "encode_ms": float(t.get("encode", 0.0)), "backbone_ms": float(t.get("backbone", 0.0)),
                       "sampling_ms": float(t.get("sampling", 0.0)),
                       "total_ms": (time.perf_counter() - work.received) * 1000, "batch_size": len(jobs)}
            response = {
                "episode_id": ep.episode_id, "seq": work.seq,
                "actions": codec.encode_tensor(np.asarray(res.actions, dtype=np.float32)),
                "progress": codec.encode_tensor(np.asarray(res.progress, dtype=np.float32)),
                "stage": int(res.stage), "subtask_index": ep.tracker.index, "subtask_count": ep.tracker.count,
                "subtask_instruction": ep.tracker.instruction(ep.instruction),
                "subtask_done": upd.subtask_done, "episode_done": upd.episode_done, "timings": timings,
            }
            self._finish(ep, job.future, response, None)
            answered.append((ep.episode_id, work.seq, ep.tracker.index, ep.tracker.count, float(res.progress[0]),
                             timings, upd.subtask_done))
        self.batcher.after_answers(lambda: self._log_answers(answered, len(jobs)))

    def _stall_noise_scale(self, tracker: SubtaskTracker) -> float | None:
        """The stall rule: a subtask still open after `stall_acts` Acts is sampled with `stall_noise_scale`
        until it completes; None (the model's own noise) otherwise, or with the rule off (0)."""
        acts = int(self.switch["stall_acts"])
        if acts and not tracker.done and tracker.steps_in_subtask >= acts:
            return float(self.switch["stall_noise_scale"])
        return None

    def _log_answers(self, answered: list[tuple], batch: int) -> None:
        """The metrics and log lines of one batch's answers (on the worker, after they are sent)."""
        for episode_id, seq, index, count, progress, timings, subtask_done in answered:
            self.metrics.observe_act({k[:-3]: v for k, v in timings.items() if k.endswith("_ms")})
            log.info("event=act episode=%s seq=%d batch=%d subtask=%d/%d progress=%.3f total_ms=%.1f%s", episode_id,
                     seq, batch, index, count, progress, timings["total_ms"], " subtask_done" if subtask_done else "")
        self.metrics.queue_depth.set(self.batcher.depth())

    def _clear_inflight(self, ep: Episode, fut: Future) -> None:
        """Under store.lock: the Act `fut` of `ep` is answered (or dropped); free its slots."""
        if ep.inflight is fut:
            ep.inflight, ep.inflight_seq = None, None
            left = self._inflight.get(ep.owner, 0) - 1
            if left > 0:
                self._inflight[ep.owner] = left
            else:
                self._inflight.pop(ep.owner, None)

    def _finish(self, ep: Episode, fut: Future, response: dict | None, err: PolicyError | None) -> None:
        with self.store.lock:
            self._clear_inflight(ep, fut)
            if response is not None:
                ep.last_seq, ep.last_response = response["seq"], response
                ep.steps += 1
                ep.last_used = self.store.clock()
        if err is not None:
            fut.set_exception(err)
        else:
            fut.set_result(response)

    def _on_drop(self, job: Job, err: PolicyError) -> None:
        """The batcher failed a queued job (deadline, model error): free its episode's slot."""
        work: _ActWork = job.payload
        with self.store.lock:
            self._clear_inflight(work.episode, job.future)

    def record_error(self, method: str, err: PolicyError, episode_id: str = "-", seq: int | None = None) -> None:
        """Count and log one error answer (the core's own, or one a transport gave itself)."""
        self.metrics.errors.labels(err.code, method).inc()
        log.warning("event=error method=%s episode=%s seq=%s code=%s message=%s", method,
                    clipped(episode_id or "-"), "-" if seq is None else seq,
                    err.code, shown(err.message, 300))

    def _observed(self, fut: Future, method: str, episode_id: str = "-", seq: int | None = None) -> Future:
        def check(f: Future) -> None:
            exc = f.exception()
            if exc is not None:
                err = exc if isinstance(exc, PolicyError) else Internal(repr(exc))
                self.record_error(method, err, episode_id, seq)
        fut.add_done_callback(check)
        return fut

