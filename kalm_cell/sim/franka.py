"""The planner's Franka description converted for MuJoCo: the same URDF, actuated, with a working gripper.

`franka_spec()` reads example-robot-data's `panda.urdf` through `kalm_planner.description` (the one description
the planner's Pinocchio model is built from), so planner and simulator share every joint origin. MuJoCo cannot
read the URDF's COLLADA visual meshes, so the visual geoms are pointed at the STL meshes of the same links, and a
`<mujoco><compiler .../></mujoco>` element gives the mesh folder and keeps every link as its own body. Then,
with MjSpec:
- the arm's joint ranges become the description variant's limits (FR3 by default), as in the planner's model;
- joint-space position actuators (PD, force-limited to Franka's joint torques) with gravity compensation, as the
  real arm's controller has;
- the gripper: finger 2 mirrors finger 1 (joint equality, the URDF's `mimic`), one position actuator drives the
  opening, force-limited to the Franka Hand's continuous grasp force;
- a `kalm_tool` site at the description's tool frame and a wrist camera on the hand.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from kalm_planner.description import (
    FINGER_MAX_OPENING,
    HAND_FRAME,
    READY_POSE,
    TOOL_FRAME,
    URDF_ARM_JOINTS,
    URDF_FINGER_JOINTS,
    FrankaDescription,
    franka_paths,
    tool_placement_in_hand,
)

WRIST_CAMERA = "wrist_camera"
# Wrist camera on the hand (like the paper's hand-mounted RealSense): 6 cm off the hand's x axis, 4 cm up its
# z axis, looking along the approach (hand +z) and tilted 15 degrees towards the fingertips.
WRIST_CAMERA_POSITION = (0.06, 0.0, 0.04)
WRIST_CAMERA_TILT = np.radians(15.0)
WRIST_CAMERA_FOVY = 58.0  # degrees (RealSense D405 colour)

# Joint-space PD gains and torque limits (Franka's published joint torque limits: 87 / 12 N m).
ARM_KP = np.array([4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0])
ARM_KV = np.array([450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0])
ARM_TORQUE = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
ARM_ARMATURE = 0.1  # reflected rotor inertia, kg m^2 (keeps the stiff PD stable at a 2 ms step)
ARM_DAMPING = 1.0
GRIPPER_KP = 2000.0
GRIPPER_KV = 40.0
GRIPPER_FORCE = 70.0  # N, Franka Hand continuous grasp force

COLLISION_GROUP = 3  # robot collision geoms: simulated, not drawn (visual geoms are group 1)
LINK_RGBA = (0.92, 0.92, 0.92, 1.0)
DARK_RGBA = (0.15, 0.15, 0.15, 1.0)
_DARK_BODIES = {"panda_link7", "panda_link8", HAND_FRAME, "panda_leftfinger", "panda_rightfinger"}
_MESH_URI = re.compile(r'filename="package://example-robot-data/robots/panda_description/meshes/'
                       r'(?:visual|collision)/(\w+)\.(?:dae|stl)"')
_LINK_BLOCK = re.compile(r'<link name="(\w+)">(.*?)</link>', re.DOTALL)


@dataclass(frozen=True)
class FrankaNames:
    """Names of the robot's MuJoCo elements (URDF names; the graph may rename the arm joints)."""

    arm_joints: tuple[str, ...] = URDF_ARM_JOINTS
    finger_joints: tuple[str, ...] = URDF_FINGER_JOINTS
    arm_actuators: tuple[str, ...] = tuple(f"actuator_{name}" for name in URDF_ARM_JOINTS)
    gripper_actuator: str = "actuator_gripper"
    tool_site: str = TOOL_FRAME
    hand_body: str = HAND_FRAME
    wrist_camera: str = WRIST_CAMERA


NAMES = FrankaNames()
HOME_POSE = READY_POSE.copy()


def _name_link_geoms(match: re.Match) -> str:
    """Name a link's <visual>/<collision> elements (MuJoCo warns once per unnamed URDF geom otherwise)."""
    link, body = match.group(1), match.group(2)
    counter = iter(range(1000))
    body = re.sub(r"<(visual|collision)>", lambda m: f'<{m.group(1)} name="{link}_{m.group(1)}{next(counter)}">',
                  body)
    return f'<link name="{link}">{body}</link>'


def mujoco_urdf_text(urdf: Path, mesh_dir: Path) -> str:
    """The URDF with every mesh pointed at `mesh_dir`'s STL of the same link and MuJoCo compiler options."""
    text = urdf.read_text()

    def to_stl(match: re.Match) -> str:
        stl = mesh_dir / f"{match.group(1)}.stl"
        if not stl.is_file():
            raise FileNotFoundError(f"{urdf}: no STL mesh {stl} for '{match.group(0)}'")
        return f'filename="{stl.name}"'

    text, count = _MESH_URI.subn(to_stl, text)
    if count == 0:
        raise ValueError(f"{urdf}: no example-robot-data mesh references found; is this the Panda URDF?")
    text = _LINK_BLOCK.sub(_name_link_geoms, text)
    robot_tag = re.search(r"<robot\b[^>]*>", text)
    if robot_tag is None:
        raise ValueError(f"{urdf}: no <robot> element")
    compiler = (f'<mujoco><compiler meshdir="{mesh_dir}" discardvisual="false" fusestatic="false" '
                f'balanceinertia="true"/></mujoco>')
    return text[:robot_tag.end()] + compiler + text[robot_tag.end():]


def franka_spec(description: FrankaDescription | None = None) -> mujoco.MjSpec:
    """MjSpec of the actuated Franka, base (panda_link0) at the spec's world origin."""
    description = description or FrankaDescription()
    paths = franka_paths()
    spec = mujoco.MjSpec.from_string(mujoco_urdf_text(paths.urdf, paths.collision_mesh_dir))
    spec.modelname = "franka"
    _set_arm_joints(spec, description)
    _style_geoms(spec)
    _add_actuators(spec)
    _add_gripper(spec)
    _add_tool_site_and_wrist_camera(spec)
    for body in spec.bodies:
        if body.name.startswith("panda_"):
            body.gravcomp = 1.0
    return spec


def _set_arm_joints(spec: mujoco.MjSpec, description: FrankaDescription) -> None:
    limits = description.limits
    for index, name in enumerate(NAMES.arm_joints):
        joint = spec.joint(name)
        joint.range = [limits.lower[index], limits.upper[index]]
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.armature = ARM_ARMATURE
        joint.damping = ARM_DAMPING


def _style_geoms(spec: mujoco.MjSpec) -> None:
    """Collision geoms simulate but are hidden; visual geoms get Franka's white links and dark hand."""
    for geom in spec.geoms:
        body_name = geom.parent.name
        if geom.contype or geom.conaffinity:
            geom.group = COLLISION_GROUP
            geom.friction = [1.5, 0.01, 0.001]  # rubber fingertips / painted links
        else:
            geom.rgba = DARK_RGBA if body_name in _DARK_BODIES else LINK_RGBA


def _position_actuator(spec: mujoco.MjSpec, name: str, joint: str, kp: float, kv: float, force: float,
                       ctrl_range: tuple[float, float]) -> None:
    actuator = spec.add_actuator(name=name, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    actuator.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    actuator.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    actuator.gainprm[0] = kp
    actuator.biasprm[:3] = [0.0, -kp, -kv]
    actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    actuator.ctrlrange = list(ctrl_range)
    actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    actuator.forcerange = [-force, force]


def _add_actuators(spec: mujoco.MjSpec) -> None:
    for index, (joint, actuator) in enumerate(zip(NAMES.arm_joints, NAMES.arm_actuators, strict=True)):
        _position_actuator(spec, actuator, joint, ARM_KP[index], ARM_KV[index], ARM_TORQUE[index],
                           tuple(spec.joint(joint).range))


def _add_gripper(spec: mujoco.MjSpec) -> None:
    first, second = NAMES.finger_joints
    mirror = spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1=second, name2=first)
    mirror.data[:5] = [0.0, 1.0, 0.0, 0.0, 0.0]  # q2 = q1
    mirror.solref = [0.005, 1.0]
    # Closed fingers press their pads together; that contact does nothing but cost solver time.
    spec.add_exclude(bodyname1="panda_leftfinger", bodyname2="panda_rightfinger")
    # Force split over the two fingers through the equality; ctrl is the opening of one finger in metres.
    _position_actuator(spec, NAMES.gripper_actuator, first, GRIPPER_KP, GRIPPER_KV, GRIPPER_FORCE / 2,
                       (0.0, FINGER_MAX_OPENING))


def _add_tool_site_and_wrist_camera(spec: mujoco.MjSpec) -> None:
    hand = spec.body(NAMES.hand_body)
    placement = tool_placement_in_hand()
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, placement[:3, :3].ravel())
    hand.add_site(name=NAMES.tool_site, pos=placement[:3, 3], quat=quat, size=[0.005, 0, 0],
                  rgba=[1, 0, 0, 0], group=4)
    # A MuJoCo camera looks along its -z with +y up: turn it half a turn about x to look along the hand's +z,
    # then tilt it about x towards the fingertips.
    camera_quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(camera_quat, np.array([1.0, 0.0, 0.0]), np.pi + WRIST_CAMERA_TILT)
    camera = hand.add_camera(name=NAMES.wrist_camera, pos=list(WRIST_CAMERA_POSITION), quat=camera_quat)
    camera.fovy = WRIST_CAMERA_FOVY


def arm_qpos_addresses(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_qposadr[model.joint(name).id] for name in NAMES.arm_joints])


def arm_dof_addresses(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_dofadr[model.joint(name).id] for name in NAMES.arm_joints])


def finger_qpos_addresses(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_qposadr[model.joint(name).id] for name in NAMES.finger_joints])
