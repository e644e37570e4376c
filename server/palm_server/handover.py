"""Moving an episode between replicas of one checkpoint: `export_episode` and `import_episode`.

An export is the episode's whole state as the transport-neutral dict of the proto's
`EpisodeExport`: seed, instructions, subtask tracker, step index, the per-frame feature ring
buffer and the states (tensors), the last answered seq and its stored reply. Nothing is pickled.
Imported on another replica of the same checkpoint, the episode's future is unchanged: the same
observations give the same answers, bit for bit, as they would have where it came from.

Export runs on the model worker after the Acts queued before it, so the state matches the last
answered seq; an Act in flight is FAILED_PRECONDITION (export after its answer). With `close` the
episode ends here (a move); without it the episode stays open (a snapshot to recover from).
Import refuses another checkpoint and an id already open here (FAILED_PRECONDITION) and any field
out of shape or range (INVALID_ARGUMENT, naming it), and a draining replica (UNAVAILABLE).

Ownership travels: only the episode's owner (the credential that opened it) can export it, the
export names that owner, and only the same credential may import it (PERMISSION_DENIED otherwise),
so an export can neither hand an episode to another caller nor charge one to another's quota.
"""

from __future__ import annotations

import dataclasses
import logging
from concurrent.futures import Future
from typing import Any

import numpy as np

from palm.config import MAX_PROGRESS_CONFIRM_ACTS
from palm_client import codec
from palm_client.errors import (
    FailedPrecondition,
    Internal,
    InvalidArgument,
    PermissionDenied,
    PolicyError,
)
from palm_server.core import PolicyCore, _failed
from palm_server.episodes import ANONYMOUS, Episode, SubtaskTracker

log = logging.getLogger("palm_server")
_TRACKER_FIELDS = [f.name for f in dataclasses.fields(SubtaskTracker)]
METHODS = ("GetLoad", "ExportEpisode", "ImportEpisode")  # the calls of one replica of many


def serve(core: PolicyCore, method: str, request: dict, credential: str = ANONYMOUS) -> Future:
    """One of METHODS, for a transport: the load report, an export or an import."""
    if method == "GetLoad":
        return core.get_load(request)
    if method == "ExportEpisode":
        return export_episode(core, request, credential)
    return import_episode(core, request, credential)


# ---------------------------------------------------------------- export

def export_episode(core: PolicyCore, request: dict, credential: str = ANONYMOUS) -> Future:
    episode_id, close = request.get("episode_id", ""), bool(request.get("close", False))
    try:
        core._check_serving()
        ep = core.store.get(episode_id, credential)
        with core.store.lock:
            if ep.inflight is not None:
                raise FailedPrecondition(f"episode_id: {episode_id[:80]!r} has Act seq={ep.inflight_seq} in flight; "
                                         "export it after that answer")
            if close:
                core.store.remove(episode_id, "was moved to another replica (ExportEpisode with close)", credential)
    except PolicyError as err:
        return _failed(err)
    out: Future = Future()

    def done(f: Future) -> None:
        exc = f.exception()
        if exc is None:
            log.info("event=export episode=%s close=%s last_seq=%d", ep.episode_id, close, ep.last_seq)
            out.set_result(f.result())
            return
        if close:
            core.store.add(ep)  # the move failed: the episode stays here
        out.set_exception(exc if isinstance(exc, PolicyError) else Internal(f"export failed: {exc!r}"))

    try:
        core.batcher.call(lambda: _snapshot(core, ep)).add_done_callback(done)
    except PolicyError as err:
        if close:
            core.store.add(ep)
        return _failed(err)
    return out


def _snapshot(core: PolicyCore, ep: Episode) -> dict[str, Any]:
    """On the model worker: the episode as an EpisodeExport dict."""
    state = core.policy.export_state(ep.policy_state)
    tracker = {name: getattr(ep.tracker, name) for name in _TRACKER_FIELDS}
    tracker["instructions"] = list(tracker["instructions"])
    out = {"episode_id": ep.episode_id, "checkpoint_hash": core.spec.checkpoint_hash,
           "replica_id": core.replica_id, "owner": ep.owner, "seed": int(ep.seed), "instruction": ep.instruction,
           "policy_instruction": state["instruction"], "step_index": int(state["step_index"]),
           "frames": codec.encode_tensor(state["frames"]), "frames_dtype": state["frames_dtype"],
           "states": codec.encode_tensor(state["states"]), "step_instructions": state["step_instructions"], "tracker": tracker,
           "last_seq": int(ep.last_seq), "steps": int(ep.steps)}
    if ep.last_response is not None:
        out["last_response"] = ep.last_response
    return out


# ---------------------------------------------------------------- import

def import_episode(core: PolicyCore, request: dict, credential: str = ANONYMOUS) -> Future:
    try:
        core._check_serving()
        core._refuse_if_draining()
        owner = request.get("owner") or ANONYMOUS
        if owner != credential:
            raise PermissionDenied("owner: the export belongs to another credential; import it with the token "
                                   "that opened the episode")
        theirs, ours = request.get("checkpoint_hash", ""), core.spec.checkpoint_hash
        if theirs != ours:
            raise FailedPrecondition(f"checkpoint_hash: the export is of checkpoint {theirs[:80]!r}, this replica "
                                     f"serves {ours!r}; import it on a replica of the same checkpoint")
        episode_id = request.get("episode_id", "")
        tracker = _check_tracker(core, request.get("tracker") or {})
        instruction = core._check_text(request.get("instruction", ""), "instruction")
        policy_instruction = core._check_text(request.get("policy_instruction", ""), "policy_instruction")
        last_seq, last_response = int(request.get("last_seq", -1)), request.get("last_response")
        if last_seq < -1:
            raise InvalidArgument(f"last_seq: expected -1 (no Act yet) or more, got {last_seq}")
        if last_response is not None:
            _check_last_response(core, last_response, episode_id, last_seq)
        state = {"seed": int(request.get("seed", 0)), "instruction": policy_instruction,
                 "step_index": int(request.get("step_index", 0)), "frames_dtype": request.get("frames_dtype", ""),
                 "frames": codec.decode_tensor(request.get("frames") or {}, "frames"),
                 "states": codec.decode_tensor(request.get("states") or {}, "states"),
                 "step_instructions": [core._check_text(t, f"step_instructions[{i}]")
                                       for i, t in enumerate(list(request.get("step_instructions") or [])[: core.spec.history + 1])]}
        if not episode_id:
            raise InvalidArgument("episode_id: required (the id the episode had where it was exported)")
        episode_id = core.store.reserve(episode_id, credential)
    except PolicyError as err:
        return _failed(err)
    out: Future = Future()

    def build():  # on the model worker
        try:
            return core.policy.import_state(state)
        except ValueError as exc:
            raise InvalidArgument(str(exc)) from None

    def opened(f: Future) -> None:
        exc = f.exception()
        if exc is not None:
            core.store.release(episode_id, credential)
            out.set_exception(exc if isinstance(exc, PolicyError) else Internal(f"import failed: {exc!r}"))
            return
        ep = Episode(episode_id, f.result(), tracker, instruction, state["seed"], last_used=core.store.clock(),
                     last_seq=last_seq, last_response=last_response, steps=int(request.get("steps", 0)),
                     owner=credential)
        core.store.add(ep)
        core.metrics.active_episodes.set(len(core.store))
        log.info("event=import episode=%s from=%s last_seq=%d", episode_id, str(request.get("replica_id", "?"))[:64],
                 last_seq)
        out.set_result({"episode_id": episode_id, "replica_id": core.replica_id, "last_seq": last_seq,
                        "steps": ep.steps})

    try:
        core.batcher.call(build).add_done_callback(opened)
    except PolicyError as err:
        core.store.release(episode_id, credential)
        return _failed(err)
    return out


def _check_tracker(core: PolicyCore, t: dict) -> SubtaskTracker:
    limit = core.config.max_subtasks
    unknown = sorted(set(t) - set(_TRACKER_FIELDS))
    if unknown:
        raise InvalidArgument(f"tracker.{unknown[0]}: unknown field; expected {_TRACKER_FIELDS}")
    instructions = [core._check_text(s, f"tracker.instructions[{i}]") for i, s in enumerate(t.get("instructions") or [])]
    count = int(t.get("count", 0))
    if not 1 <= count <= limit or (instructions and len(instructions) != count):
        raise InvalidArgument(f"tracker.count: expected 1..{limit} (and one instruction per subtask when "
                              f"given), got {count} with {len(instructions)} instructions")
    index, dwell = int(t.get("index", 0)), int(t.get("steps_in_subtask", 0))
    if not 0 <= index <= count or dwell < 0:
        raise InvalidArgument(f"tracker.index: expected 0..{count} and steps_in_subtask >= 0, got {index} and {dwell}")
    threshold, min_steps = float(t.get("threshold", -1)), int(t.get("min_steps", 0))
    if not 0 <= threshold <= 1 or min_steps < 1:
        raise InvalidArgument(f"tracker.threshold: expected 0..1 and min_steps >= 1, got {threshold} and {min_steps}")
    confirm, above = int(t.get("confirm_acts", 1)), int(t.get("acts_above", 0))
    if not 1 <= confirm <= MAX_PROGRESS_CONFIRM_ACTS or above < 0:
        raise InvalidArgument(f"tracker.confirm_acts: expected 1..{MAX_PROGRESS_CONFIRM_ACTS} and acts_above >= 0, "
                              f"got {confirm} and {above}")
    done_confirm = int(t.get("done_confirm_acts", 0))
    if not 0 <= done_confirm <= MAX_PROGRESS_CONFIRM_ACTS:
        raise InvalidArgument(f"tracker.done_confirm_acts: expected 0..{MAX_PROGRESS_CONFIRM_ACTS} (0: as confirm_acts), "
                              f"got {done_confirm}")
    fields = {k: v for k, v in t.items() if k in _TRACKER_FIELDS}
    fields.update(count=count, instructions=instructions, index=index, steps_in_subtask=dwell, threshold=threshold,
                  min_steps=min_steps, confirm_acts=confirm, acts_above=above, done_confirm_acts=done_confirm)
    return SubtaskTracker(**fields)


def _check_last_response(core: PolicyCore, r: dict, episode_id: str, last_seq: int) -> None:
    s = core.spec
    if r.get("episode_id") != episode_id or int(r.get("seq", -2)) != last_seq:
        raise InvalidArgument(f"last_response: expected the reply to seq {last_seq} of {episode_id[:80]!r}, got seq "
                              f"{r.get('seq')} of {str(r.get('episode_id'))[:80]!r}")
    for name, shape in (("actions", (s.chunk, s.action_dim)), ("progress", (s.chunk,))):
        a = codec.decode_tensor(r.get(name) or {}, f"last_response.{name}")
        if a.shape != shape or a.dtype != np.float32 or not np.isfinite(a).all():
            raise InvalidArgument(f"last_response.{name}: expected {shape} finite float32, got {a.shape} {a.dtype}")
    if len(str(r.get("subtask_instruction", ""))) > core.config.max_instruction_chars:
        raise InvalidArgument(f"last_response.subtask_instruction: expected at most "
                              f"{core.config.max_instruction_chars} characters")
