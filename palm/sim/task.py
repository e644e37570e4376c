"""Task variants (instruction, subtasks, assignment) and the paper's success detectors.

The paper's task puts three fruits into three containers: six subtasks, pick then place, for each
fruit. A `TaskVariant` is one assignment of 1 to 3 fruits to distinct containers in an order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from palm.sim.scene import CONTAINER_BY_NAME, CONTAINERS, FRUIT_BY_NAME, FRUITS

PAPER_INSTRUCTION = (
    "Put the pineapple on the white plate, the grape on the white bowl, and the orange on the blue bowl."
)


def _phrase(name: str) -> str:
    return name.replace("_", " ")


@dataclass(frozen=True)
class Subtask:
    """One step of a variant. kind is "pick" or "place"; container is None for a pick."""

    kind: str
    obj: str
    container: str | None
    instruction: str


@dataclass(frozen=True)
class TaskVariant:
    """An instruction, its ordered subtasks, and the fruit -> container assignment behind them."""

    instruction: str
    assignment: tuple[tuple[str, str], ...]
    subtasks: tuple[Subtask, ...] = field(default=())

    @staticmethod
    def from_assignment(assignment, instruction: str | None = None) -> "TaskVariant":
        """Build the subtasks (pick X, place X on/in Y, ...) and the full instruction."""
        assignment = tuple((str(f), str(c)) for f, c in assignment)
        if not 1 <= len(assignment) <= 3:
            raise ValueError(f"assignment: expected 1 to 3 (fruit, container) pairs, got {len(assignment)}")
        for f, c in assignment:
            if f not in FRUIT_BY_NAME:
                raise ValueError(f"assignment fruit: expected one of {sorted(FRUIT_BY_NAME)}, got {f!r}")
            if c not in CONTAINER_BY_NAME:
                raise ValueError(
                    f"assignment container: expected one of {sorted(CONTAINER_BY_NAME)}, got {c!r}")
        if len({f for f, _ in assignment}) != len(assignment) or len({c for _, c in assignment}) != len(
                assignment):
            raise ValueError(f"assignment: fruits and containers must be distinct, got {assignment}")
        subtasks = []
        clauses = []
        for f, c in assignment:
            prep = "on" if CONTAINER_BY_NAME[c].kind == "plate" else "in"
            subtasks.append(Subtask("pick", f, None, f"pick up the {_phrase(f)}"))
            subtasks.append(Subtask("place", f, c, f"place the {_phrase(f)} {prep} the {_phrase(c)}"))
            clauses.append(f"the {_phrase(f)} {prep} the {_phrase(c)}")
        if instruction is None:
            if len(clauses) == 1:
                body = clauses[0]
            elif len(clauses) == 2:
                body = f"{clauses[0]} and {clauses[1]}"
            else:
                body = f"{', '.join(clauses[:-1])}, and {clauses[-1]}"
            instruction = f"Put {body}."
        return TaskVariant(instruction, assignment, tuple(subtasks))

    @property
    def subtask_instructions(self) -> list[str]:
        return [s.instruction for s in self.subtasks]


PAPER_VARIANT = TaskVariant.from_assignment(
    (("pineapple", "white_plate"), ("grape", "white_bowl"), ("orange", "blue_bowl")),
    instruction=PAPER_INSTRUCTION,
)


def sample_variant(seed: int, n_objects: int | None = None) -> TaskVariant:
    """A random variant: 1 to 3 fruits (or `n_objects`), random order, distinct containers."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 4)) if n_objects is None else int(n_objects)
    if not 1 <= n <= 3:
        raise ValueError(f"n_objects: expected 1, 2 or 3, got {n}")
    fruits = [FRUITS[i].name for i in rng.permutation(len(FRUITS))[:n]]
    containers = [CONTAINERS[i].name for i in rng.permutation(len(CONTAINERS))[:n]]
    return TaskVariant.from_assignment(tuple(zip(fruits, containers)))


def variant_from_name(name: str, seed: int) -> TaskVariant:
    """"paper" -> the paper's task; "random" -> sample_variant(seed); "chainN" -> N random objects."""
    if name == "paper":
        return PAPER_VARIANT
    if name == "random":
        return sample_variant(seed)
    if name.startswith("chain") and name[5:].isdigit():
        return sample_variant(seed, int(name[5:]))
    raise ValueError(f"variant: expected 'paper', 'random' or 'chain1'..'chain3', got {name!r}")


# ----------------------------------------------------------------------------- detectors

LIFT_CLEARANCE = 0.03  # pick: the fruit's lowest point this far above the table
RETRACT_DISTANCE = 0.07  # place: tool centre this far from the fruit, gripper open
STILL_SPEED = 0.05  # m/s: "stays stable"
STABLE_STEPS = 2  # control steps a place condition must hold


class SceneIndex:
    """Ids of the bodies and geoms the detectors and labels look up."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.body = {n: model.body(n).id for n in
                     [f.name for f in FRUITS] + [c.name for c in CONTAINERS]}
        self.table_geom = model.geom("table").id
        self.finger_bodies = {model.body("finger_left").id, model.body("finger_right").id}
        self.gripper_bodies = self.finger_bodies | {model.body("hand").id}
        self.container_geoms = {
            c.name: {g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(c.name).id}
            for c in CONTAINERS
        }
        self.tcp_site = model.site("tcp").id

    def contacts_of(self, data: mujoco.MjData, body: int) -> list[tuple[int, int]]:
        """(own geom, other geom) for every active contact of `body`."""
        out = []
        bid = self.model.geom_bodyid
        for i in range(data.ncon):
            c = data.contact[i]
            g1, g2 = c.geom1, c.geom2
            if bid[g1] == body:
                out.append((g1, g2))
            elif bid[g2] == body:
                out.append((g2, g1))
        return out


def fruit_bottom(model: mujoco.MjModel, data: mujoco.MjData, fruit: str) -> float:
    """Lowest point of the fruit's collision shape (sphere or lying capsule)."""
    spec = FRUIT_BY_NAME[fruit]
    gid = model.geom(fruit).id
    centre = data.geom_xpos[gid]
    if spec.shape == "sphere":
        return float(centre[2] - spec.size[0])
    axis = data.geom_xmat[gid].reshape(3, 3)[:, 2]
    return float(centre[2] - spec.size[0] - abs(axis[2]) * spec.size[1])


def is_grasped(index: SceneIndex, data: mujoco.MjData, fruit: str) -> bool:
    """Both fingers touch the fruit."""
    bid = index.model.geom_bodyid
    touching = {bid[other] for _, other in index.contacts_of(data, index.body[fruit])}
    return index.finger_bodies <= touching


def pick_done(index: SceneIndex, data: mujoco.MjData, fruit: str) -> bool:
    """Pick: grasped and lifted clear of the table (its only contacts are the gripper)."""
    if not is_grasped(index, data, fruit):
        return False
    if fruit_bottom(index.model, data, fruit) < LIFT_CLEARANCE:
        return False
    bid = index.model.geom_bodyid
    return all(bid[other] in index.gripper_bodies for _, other in index.contacts_of(data, index.body[fruit]))


def _retracted(index: SceneIndex, data: mujoco.MjData, fruit: str, gripper_open: bool) -> bool:
    if not gripper_open:
        return False
    bid = index.model.geom_bodyid
    if any(bid[o] in index.gripper_bodies for _, o in index.contacts_of(data, index.body[fruit])):
        return False
    tcp = data.site_xpos[index.tcp_site]
    return float(np.linalg.norm(tcp - data.xpos[index.body[fruit]])) > RETRACT_DISTANCE


def _still(index: SceneIndex, data: mujoco.MjData, fruit: str) -> bool:
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(index.model, data, mujoco.mjtObj.mjOBJ_BODY, index.body[fruit], vel, 0)
    return float(np.linalg.norm(vel[3:])) < STILL_SPEED


def on_container(index: SceneIndex, data: mujoco.MjData, fruit: str, container: str) -> bool:
    """The fruit rests on / in the container (geometry only, gripper ignored)."""
    spec = CONTAINER_BY_NAME[container]
    rel = data.xpos[index.body[fruit]] - data.xpos[index.body[container]]
    if float(np.hypot(rel[0], rel[1])) > spec.radius:
        return False
    contacts = index.contacts_of(data, index.body[fruit])
    geoms = index.container_geoms[container]
    if spec.kind == "plate":
        # fully supported by the plate: touches it, touches neither the table nor another container
        touches_plate = any(o in geoms for _, o in contacts)
        touches_table = any(o == index.table_geom for _, o in contacts)
        return touches_plate and not touches_table
    # inside the bowl: centre below the rim, above the floor
    return bool(0.0 < rel[2] < spec.rim_height)


def place_done(index: SceneIndex, data: mujoco.MjData, fruit: str, container: str,
               gripper_open: bool) -> bool:
    """Place: on / in the container, the gripper open and retracted, and the fruit at rest."""
    return (on_container(index, data, fruit, container)
            and _retracted(index, data, fruit, gripper_open)
            and _still(index, data, fruit))
