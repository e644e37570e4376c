"""A scripted expert that solves every task variant from privileged simulator state.

Per fruit: approach above it (yaw aligned across an elongated fruit), descend, close, lift
(pick), carry over the container, lower, open, retract (place). It recovers from a failed grasp
or a drop by picking again. Timing, heights, speeds and approach offsets are randomized per
episode from its seed, so demonstrations differ. It records the keyframes the progress labels
anchor on: "grasp_contact" (first step both fingers touch the fruit, once per grasp attempt) and
"release" (the step the gripper opens over the container).

With `turn_descending` the expert does not wait above the fruit for its turn: it descends as soon as it is
above it, turning on the way down at a speed that lands it at the grasp height as the turn ends, and closes once
both are reached. A policy that cannot read its yaw error from the frames then learns "go down and turn", never
"hover until the turn is done" (docs/fruit-tiny.md, "Where the first pick fails").

Recovery demonstrations: with `miss_rate` > 0 the first grasp attempt of a pick subtask is, with
that probability, aimed `MISS_DISTANCE` beside the fruit, so the gripper closes on nothing; the
expert then lifts, sees the hand empty and re-reaches. Such a miss records the keyframes
"miss_start" (its approach begins), "miss_close" (the gripper closes beside the fruit),
"miss_lift" (the empty lift begins) and, once the hand is seen empty, "retry" (the new attempt
begins). The approach and the close of a miss are not actions to imitate (the trainer drops those
windows); the empty lift, the re-reach and the progress falling back to 0 are what it teaches.
"""

from __future__ import annotations

import numpy as np

from palm.sim.arm import wrap_angle
from palm.sim.env import YAW_LIMIT, FruitTableEnv
from palm.sim.scene import CONTAINER_BY_NAME, FRUIT_BY_NAME
from palm.sim.task import is_grasped
from palm_client.contract import EXPERT_SEED_OFFSET

DETOUR_STEPS = (2, 7)  # control steps a detour lasts: [low, high)
DETOUR_PHASES = ("approach", "transit")  # free-space motion at hover height, the gripper's state fixed
REACHED = 0.006  # metres
YAW_REACHED = 0.06  # radians
MAX_TURN = 0.2  # radians of yaw per control step, the expert's own turns and a turning detour's
MISS_DISTANCE = (0.035, 0.06)  # metres between the fruit and a deliberate miss's grasp point


def capsule_grasp_yaw(axis: np.ndarray) -> float:
    """The tool yaw that grasps a capsule lying along `axis` (3,): the fingers close across it, tool x
    along it; the gripper is symmetric, so the yaw is taken modulo pi, in [-pi/2, pi/2)."""
    return float(wrap_angle(2 * np.arctan2(axis[1], axis[0]))) / 2


class ScriptedExpert:
    """expert = ScriptedExpert(env, seed); action = expert.act() after every env.reset / env.step."""

    def __init__(self, env: FruitTableEnv, seed: int = 0, miss_rate: float = 0.0, nearest_yaw: bool = False,
                 turn_within: float | None = None, turn_descending: bool = False):
        if not 0.0 <= miss_rate <= 1.0:
            raise ValueError(f"miss_rate: expected a probability in [0, 1], got {miss_rate}")
        if turn_within is not None and not turn_within > 0:
            raise ValueError(f"turn_within: expected a distance > 0 in metres (or None), got {turn_within}")
        self.env = env
        self.seed = seed
        self.miss_rate = float(miss_rate)
        self.nearest_yaw = bool(nearest_yaw)
        # None: turn to the grasp yaw from the start of the approach; a distance: hold the yaw until the tool is
        # that close (xy) to the point above the fruit, then turn there, where the wrist camera sees the fruit
        self.turn_within = None if turn_within is None else float(turn_within)
        self.turn_descending = bool(turn_descending)  # descend while turning, not after (the module's docstring)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = int(seed)
        rng = np.random.default_rng(self.seed + EXPERT_SEED_OFFSET)
        self.rng = rng
        self.speed = float(rng.uniform(0.038, 0.05))  # metres per control step, far from goals
        self.hover = float(rng.uniform(0.14, 0.17))
        self.close_wait = int(rng.integers(3, 5))
        self.release_wait = int(rng.integers(2, 4))
        self.keyframes: list[dict] = []
        self._subtask = -1
        self._phase = "approach"
        self._wait = 0
        self._offset = np.zeros(2)
        self._yaw_noise = 0.0
        self._stuck = 0
        self._contact_recorded = False
        # its own stream: the demonstrations' other random draws are the same with or without misses
        self._miss_rng = np.random.default_rng([self.seed + EXPERT_SEED_OFFSET, 1])
        self._miss = None  # (2,) xy offset of the current attempt's deliberate miss, or None

    @property
    def phase(self) -> str:
        """approach, descend, close, lift (a pick), transit, lower, release, retract (a place)."""
        return self._phase

    # ------------------------------------------------------------------ helpers

    def _move(self, goal: np.ndarray, slow: bool = False, over_steps: float = 1.0) -> tuple[np.ndarray, float]:
        """Delta towards `goal` for the commanded tool position, spread over at least `over_steps` steps;
        returns (delta, distance left)."""
        err = goal - self.env.target_pos
        dist = float(np.linalg.norm(err))
        limit = min(0.02 if slow else self.speed, dist / max(over_steps, 1.0))
        step = err if dist <= limit else err * (limit / dist)
        return step, dist

    def _grasp_yaw(self, fruit: str) -> float:
        if FRUIT_BY_NAME[fruit].shape != "capsule":
            return self._yaw_noise
        goal = capsule_grasp_yaw(self.env.object_axis(fruit)) + self._yaw_noise
        if self.nearest_yaw:  # the equivalent nearest the tool's yaw (within its limit): the state sets the turn
            now = float(self.env.target_rpy[2])
            reachable = [g for g in (goal - np.pi, goal, goal + np.pi) if abs(g) <= YAW_LIMIT]
            goal = min(reachable, key=lambda g: abs(g - now))
        return goal

    def _yaw_delta(self, yaw_goal: float) -> tuple[float, float]:
        err = float(yaw_goal - self.env.target_rpy[2])  # no wrap: yaw goals stay within the tool's +-YAW_LIMIT
        return float(np.clip(err, -MAX_TURN, MAX_TURN)), abs(err)

    def _keyframe(self, kind: str) -> None:
        self.keyframes.append({"step": self.env.step_count, "kind": kind, "subtask": self._subtask})

    def _new_subtask(self, first_pick: bool = False) -> None:
        """Plan a new attempt; `first_pick`: the first attempt of a pick subtask (it may be a miss)."""
        if self._miss is not None:  # the miss is over: the hand was seen empty
            self._keyframe("retry")
            self._miss = None
        self._phase = "approach"
        self._wait = 0
        self._stuck = 0
        self._offset = self.rng.uniform(-0.004, 0.004, 2)
        self._yaw_noise = float(self.rng.uniform(-0.15, 0.15))
        if first_pick and self.miss_rate > 0 and self._miss_rng.random() < self.miss_rate:
            angle = self._miss_rng.uniform(0, 2 * np.pi)
            self._miss = self._miss_rng.uniform(*MISS_DISTANCE) * np.array([np.cos(angle), np.sin(angle)])
            self._keyframe("miss_start")

    def _action(self, dpos, dyaw: float, close: bool) -> np.ndarray:
        a = np.zeros(7, dtype=np.float32)
        a[:3] = dpos
        a[3:5] = -0.5 * self.env.target_rpy[:2]  # keep the tool pointing down
        a[5] = dyaw
        a[6] = float(close)
        return a

    # ------------------------------------------------------------------ policy

    def act(self) -> np.ndarray:
        env = self.env
        sub = env.subtask
        if sub is None:
            return self._action(np.zeros(3), 0.0, False)
        if env.subtask_index != self._subtask:  # a detector fired: plan the next subtask
            self._subtask = env.subtask_index
            self._miss = None  # a miss that grasped after all: the pick is done
            self._new_subtask(first_pick=sub.kind == "pick")
            if sub.kind == "place":  # the pick just succeeded: the fruit is in the hand
                self._phase = "transit"
        fruit = sub.obj
        held = is_grasped(env.index, env.data, fruit)
        if sub.kind == "place" and not held and self._phase in ("transit", "lower"):
            self._new_subtask()  # dropped on the way: pick it again
        if self._phase in ("approach", "descend", "close", "lift"):
            return self._pick(fruit, held, sub.kind == "place")
        return self._place(fruit, sub.container)

    def _pick(self, fruit: str, held: bool, then_place: bool) -> np.ndarray:
        env = self.env
        pos, _ = env.body_pose(fruit)
        yaw_goal = self._grasp_yaw(fruit)
        grasp_z = max(pos[2], 0.018)
        goal_xy = pos[:2] + self._offset + (self._miss if self._miss is not None else 0.0)
        if self._phase == "approach":
            dpos, dist = self._move(np.array([*goal_xy, self.hover]))
            dyaw, yaw_err = self._yaw_delta(yaw_goal)
            if self.turn_within is not None and np.linalg.norm(goal_xy - env.target_pos[:2]) > self.turn_within:
                dyaw = 0.0  # not there yet: the descend gate below still waits for the turn
            if dist < REACHED and (self.turn_descending or yaw_err < YAW_REACHED):
                self._phase = "descend"
            if self._phase == "approach" or not self.turn_descending:
                return self._action(dpos, dyaw, False)
        if self._phase == "descend":  # a turn_descending expert starts down in the step it arrives above the fruit
            dyaw, yaw_err = self._yaw_delta(yaw_goal)
            turn_steps = yaw_err / MAX_TURN if self.turn_descending else 1.0  # the rest of the turn, in steps
            dpos, dist = self._move(np.array([*goal_xy, grasp_z]), slow=self.env.target_pos[2] < grasp_z + 0.05,
                                    over_steps=turn_steps)
            if dist < REACHED * 0.6 and (not self.turn_descending or yaw_err < YAW_REACHED):
                self._phase, self._wait, self._contact_recorded = "close", 0, False
                if self._miss is not None:
                    self._keyframe("miss_close")
            return self._action(dpos, dyaw, False)
        if self._phase == "close":
            if held and not self._contact_recorded:  # once per grasp attempt
                self._contact_recorded = True
                self._keyframe("grasp_contact")
            self._wait += 1
            if self._wait > self.close_wait + 2:
                self._phase, self._wait = "lift", 0
                if self._miss is not None:
                    self._keyframe("miss_lift")
            return self._action(np.zeros(3), 0.0, True)
        # lift
        dpos, dist = self._move(np.array([*env.target_pos[:2], self.hover]))
        if dist < REACHED:
            self._wait += 1
            if then_place and held:
                self._phase = "transit"
            elif self._wait > 4:  # not lifted after all: open and try again
                self._new_subtask()
                return self._action(np.zeros(3), 0.0, False)
        if not held and env.target_pos[2] > pos[2] + 0.04:
            self._new_subtask()  # slipped out while lifting
            return self._action(np.zeros(3), 0.0, False)
        return self._action(dpos, 0.0, True)

    def _place(self, fruit: str, container: str) -> np.ndarray:
        env = self.env
        spec = CONTAINER_BY_NAME[container]
        cpos, _ = env.body_pose(container)
        # open with the fruit's bottom ~1 cm over the rim: it drops onto the plate / into the bowl
        release_z = spec.rim_height + 0.012 + FRUIT_BY_NAME[fruit].size[0]
        goal_xy = cpos[:2] + self._offset
        if self._phase == "transit":
            dpos, dist = self._move(np.array([*goal_xy, max(self.hover, release_z + 0.04)]))
            if dist < REACHED * 2:
                self._phase = "lower"
            return self._action(dpos, 0.0, True)
        if self._phase == "lower":
            dpos, dist = self._move(np.array([*goal_xy, release_z]), slow=True)
            if dist < REACHED:
                self._phase, self._wait = "release", 0
                self._keyframe("release")
                return self._action(np.zeros(3), 0.0, False)
            return self._action(dpos, 0.0, True)
        if self._phase == "release":
            self._wait += 1
            if self._wait >= self.release_wait:
                self._phase, self._wait = "retract", 0
            return self._action(np.zeros(3), 0.0, False)
        # retract, then wait for the detector (the fruit must come to rest)
        dpos, dist = self._move(np.array([*env.target_pos[:2], self.hover]))
        if dist < REACHED:
            self._stuck += 1
            if self._stuck > 15:  # the fruit missed the container: pick it again
                self._new_subtask()
        return self._action(dpos, 0.0, False)


class Detours:
    """Corrective demonstrations (DART / DAgger-style): during the expert's free-space motion a
    detour begins with probability `rate` per step and, for `steps` steps, something other than the
    expert drives the arm: by default a move sideways in a random horizontal direction at the
    expert's speed (with `turn`, the tool also turns at a random yaw rate up to `MAX_TURN`), or
    `driver.action()` (e.g. a trained policy: `palm.data.policy_driver`). The recorded action stays
    the expert's own, which points back to its goal from wherever the detour took the arm: the
    states a policy drifts into, labelled with the way back.

    executed = detours.executed(action) after every `expert.act()`; `detours.steps` counts the
    steps that were not the expert's."""

    def __init__(self, expert: "ScriptedExpert", rate: float, driver=None, steps: tuple[int, int] = DETOUR_STEPS,
                 turn: bool = False):
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"--detour-rate: expected a probability in [0, 1], got {rate}")
        self.expert, self.rate, self.driver, self.span, self.turn = expert, float(rate), driver, steps, bool(turn)
        self.rng = np.random.default_rng([expert.seed + EXPERT_SEED_OFFSET, 2])  # its own stream: the rest is unchanged
        self.left, self.move, self.yaw_rate, self.steps = 0, np.zeros(3), 0.0, 0

    def executed(self, action: np.ndarray) -> np.ndarray:
        """The action to send to the simulator for the expert's `action` (7,)."""
        if self.left == 0 and self.rate > 0 and self.expert.phase in DETOUR_PHASES and self.rng.random() < self.rate:
            angle = self.rng.uniform(0, 2 * np.pi)
            self.left = int(self.rng.integers(*self.span))
            self.move = self.expert.speed * np.array([np.cos(angle), np.sin(angle), 0.0])
            if self.turn:  # drawn only then: the detours of a collection without turns are unchanged
                self.yaw_rate = float(self.rng.uniform(-MAX_TURN, MAX_TURN))
        if self.left == 0:
            return action
        self.left -= 1
        self.steps += 1
        if self.driver is not None:
            return np.asarray(self.driver.action(), np.float32)
        out = np.array(action, np.float32, copy=True)
        out[:3] = self.move  # sideways at hover height; the gripper stays the expert's
        if self.turn:
            out[5] = self.yaw_rate  # (dx, dy, dz, droll, dpitch, dyaw, gripper): roll and pitch stay the expert's
        return out


def run_expert_episode(
    env: FruitTableEnv, seed: int, on_step=None, miss_rate: float = 0.0, nearest_yaw: bool = False
) -> dict:
    """Roll out one expert episode; on_step(obs, action, info) is called after every step."""
    obs, info = env.reset(seed=seed)
    expert = ScriptedExpert(env, seed, miss_rate, nearest_yaw)
    done = False
    while not done:
        action = expert.act()
        obs, _, terminated, truncated, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, info)
        done = terminated or truncated
    return {"subtasks_completed": info["subtasks_completed"], "subtask_count": info["subtask_count"],
            "steps": env.step_count, "keyframes": expert.keyframes, "success": info["success"]}
