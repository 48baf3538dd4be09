"""The Clearpath Jackal robot: MJCF asset, constants and a loader that adds obstacle slots.

    model, ids = load_model(box_slots=4, cylinder_slots=4)   # mujoco.MjModel, slots parked

Obstacles are a fixed number of static geoms on the world body (a "slot" each: boxes for
benches and tables, cylinders for trees, bollards and boulders), so one compiled MJX step serves
every world: `sim.world.env` moves and resizes the slots per world (batched geom_pos / geom_size /
geom_quat) and parks unused ones far below the ground. The slots hold the obstacles nearest the
robot, refreshed every control period, so a world's 64 obstacles cost the physics only a few
collision pairs (the robot moves at most 0.2 m per period).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from sim.world.jackal import constants

# Unused obstacle slots are parked here (far away and below the floor), where nothing touches them.
PARK_XYZ = (-1.0e4, -1.0e4, -50.0)
PARK_HALF_SIZE = 0.05


def park_position(slot: int) -> list[float]:
    """Where empty slot number `slot` waits: far away, below the floor, apart from the others."""
    return [PARK_XYZ[0] - 3.0 * slot, PARK_XYZ[1], PARK_XYZ[2]]


@dataclasses.dataclass(frozen=True)
class ModelIds:
    """Indices into the compiled model that the environment uses (host ints / tuples)."""

    floor_geom: int
    chassis_geom: int
    box_geoms: tuple[int, ...]
    cylinder_geoms: tuple[int, ...]
    wheel_qvel: tuple[int, ...]  # dof addresses of the 4 wheel joints, order constants.WHEEL_JOINTS
    left_actuators: tuple[int, ...]
    right_actuators: tuple[int, ...]
    base_body: int


def load_model(box_slots: int = 0, cylinder_slots: int = 0) -> tuple[mujoco.MjModel, ModelIds]:
    """Compiles jackal.xml plus obstacle slots: `box_slots` boxes and `cylinder_slots` cylinders
    (contype 0 / conaffinity 2: they collide with the chassis bumper only)."""
    spec = mujoco.MjSpec.from_file(str(constants.XML_PATH))
    slots = [("box", mujoco.mjtGeom.mjGEOM_BOX, i) for i in range(box_slots)]
    slots += [("cylinder", mujoco.mjtGeom.mjGEOM_CYLINDER, i) for i in range(cylinder_slots)]
    for n, (kind, geom_type, i) in enumerate(slots):
        g = spec.worldbody.add_geom()
        g.name = f"{constants.OBSTACLE_GEOM_PREFIX}{kind}_{i}"
        g.type = geom_type
        g.size = [PARK_HALF_SIZE] * 3
        # A pose other than the body frame's, so the compiler does not mark the geom "sameframe"
        # (MJX would then ignore the batched geom_pos / geom_quat).
        g.pos = park_position(n)
        g.quat = [np.cos(0.1), 0.0, 0.0, np.sin(0.1)]
        g.contype = 0
        g.conaffinity = 2
        g.rgba = [0.4, 0.3, 0.2, 1.0]
    model = spec.compile()

    def geom(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def actuators(names):
        return tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names)

    ids = ModelIds(
        floor_geom=geom(constants.FLOOR_GEOM),
        chassis_geom=geom(constants.CHASSIS_GEOM),
        box_geoms=tuple(geom(f"{constants.OBSTACLE_GEOM_PREFIX}box_{i}") for i in range(box_slots)),
        cylinder_geoms=tuple(geom(f"{constants.OBSTACLE_GEOM_PREFIX}cylinder_{i}") for i in range(cylinder_slots)),
        wheel_qvel=tuple(int(model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)])
                         for j in constants.WHEEL_JOINTS),
        left_actuators=actuators(constants.LEFT_ACTUATORS),
        right_actuators=actuators(constants.RIGHT_ACTUATORS),
        base_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, constants.BASE_BODY),
    )
    return model, ids
