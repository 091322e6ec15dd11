"""The one Franka description shared by the planner and the MuJoCo cell.

Geometry and kinematics come from example-robot-data's Panda (installed with `pin`, offline): `panda.urdf`
(STL collision meshes), `panda_collision.urdf` (the same kinematics with sphere/cylinder collision primitives)
and `panda.srdf` (collision pairs that can never touch). The FR3 has the Panda's kinematic chain (same joint
origins), so one URDF serves both; what differs is the joint limits, which `JointLimits` carries for each variant
and which override the URDF's when a model is loaded.

Tool frame `kalm_tool`: the centre between the fingertips, `TOOL_OFFSET_FROM_HAND` = 0.1034 m along the
`panda_hand` z axis, no rotation. This is Franka's documented flange-to-TCP transform for the Franka Hand
(F_T_EE / NE_T_EE: 0.1034 m along z, with the hand's -45 deg yaw already in `panda_hand`), and the same
offset as example-robot-data's `panda_hand_tcp` link.

The arm's joint names on the graph are configurable (franka_ros2 publishes `fr3_joint1..7`); inside the model
the joints keep their URDF names `panda_joint1..7`. `FrankaDescription.arm_positions` maps between the two.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pinocchio is imported lazily: the description's constants must not need it
    import pinocchio as pin

URDF_ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
URDF_FINGER_JOINTS: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")
FR3_JOINT_NAMES: tuple[str, ...] = tuple(f"fr3_joint{i}" for i in range(1, 8))
PANDA_JOINT_NAMES: tuple[str, ...] = URDF_ARM_JOINTS

TOOL_FRAME = "kalm_tool"
TOOL_PARENT_FRAME = "panda_hand"
TOOL_OFFSET_FROM_HAND = 0.1034  # metres along panda_hand z: fingertip centre (Franka's F_T_EE for its hand)
HAND_FRAME = "panda_hand"
FINGER_MAX_OPENING = 0.04  # metres per finger (URDF limit); the gripper is 0.08 m wide fully open

# The SRDF's "default" group state: Franka's ready pose, inside both variants' limits.
READY_POSE = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])

ROBOT_DATA_PACKAGE = "example-robot-data"
PANDA_RELATIVE_DIR = Path("share/example-robot-data/robots/panda_description")


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of the 7 arm joints (rad, rad/s, rad/s^2, rad/s^3), in URDF joint order."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "velocity", "acceleration", "jerk"):
            values = np.asarray(getattr(self, name), dtype=float)
            if values.shape != (7,):
                raise ValueError(f"JointLimits.{name}: expected 7 values, got shape {values.shape}")
            values.setflags(write=False)
            object.__setattr__(self, name, values)
        if np.any(self.lower >= self.upper):
            raise ValueError("JointLimits: every lower position limit must be below its upper limit")

    def contains(self, q: np.ndarray, tolerance: float = 0.0) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tolerance) and np.all(q <= self.upper + tolerance))


# Franka Research 3, "Robot and interface specifications" (Franka documentation, joint space limits).
FR3_LIMITS = JointLimits(
    lower=np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    upper=np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    velocity=np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    acceleration=np.full(7, 10.0),
    jerk=np.full(7, 5000.0),
)

# Franka Emika Panda, same documentation (the limits libfranka enforces on a Panda).
PANDA_LIMITS = JointLimits(
    lower=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    upper=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
    velocity=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
    acceleration=np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
    jerk=np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
)

ROBOT_VARIANTS: dict[str, JointLimits] = {"fr3": FR3_LIMITS, "panda": PANDA_LIMITS}
DEFAULT_JOINT_NAMES: dict[str, tuple[str, ...]] = {"fr3": FR3_JOINT_NAMES, "panda": PANDA_JOINT_NAMES}


class RobotDataMissingError(FileNotFoundError):
    """example-robot-data (installed with `pin`) is not where the description expects it."""


@dataclass(frozen=True)
class FrankaPaths:
    """Files of the example-robot-data Panda description."""

    package_dir: Path  # .../robots/panda_description
    urdf: Path  # STL collision meshes
    collision_urdf: Path  # sphere/cylinder collision primitives
    srdf: Path

    @property
    def share_dir(self) -> Path:
        """Directory that resolves the URDF's `package://example-robot-data/...` mesh URIs."""
        return self.package_dir.parents[2]

    @property
    def collision_mesh_dir(self) -> Path:
        return self.package_dir / "meshes" / "collision"

    @property
    def visual_mesh_dir(self) -> Path:
        return self.package_dir / "meshes" / "visual"


def franka_paths() -> FrankaPaths:
    """Locate the Panda files of the installed example-robot-data, or say how to install them."""
    fix = "install the pinned `pin` and `example-robot-data` packages (`make setup`)"
    try:
        distribution = importlib.metadata.distribution(ROBOT_DATA_PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        raise RobotDataMissingError(f"the Python package '{ROBOT_DATA_PACKAGE}' is not installed: {fix}") from None
    marker = next((f for f in distribution.files or () if str(f).endswith("panda_description/urdf/panda.urdf")),
                  None)
    if marker is None:
        raise RobotDataMissingError(f"'{ROBOT_DATA_PACKAGE}' is installed but ships no panda_description: {fix}")
    package_dir = Path(distribution.locate_file(marker)).parents[1]
    paths = FrankaPaths(package_dir=package_dir, urdf=package_dir / "urdf" / "panda.urdf",
                        collision_urdf=package_dir / "urdf" / "panda_collision.urdf",
                        srdf=package_dir / "srdf" / "panda.srdf")
    for path in (paths.urdf, paths.collision_urdf, paths.srdf):
        if not path.is_file():
            raise RobotDataMissingError(f"missing robot description file {path}: {fix}")
    return paths


@dataclass(frozen=True)
class FrankaDescription:
    """Which Franka, and how its arm joints are named on the graph.

    variant: "fr3" or "panda" (selects `limits`). joint_names: the 7 arm joint names as published on
    `/joint_states`, in URDF order joint1..joint7 (default: fr3_joint1..7 for "fr3", panda_joint1..7 for "panda").
    finger_opening: metres per finger at which the fingers are locked in the planning model (0..0.04);
    open is the conservative choice for collision checking.
    collision_geometry: "primitives" (panda_collision.urdf, fast) or "meshes" (panda.urdf STL meshes).
    """

    variant: str = "fr3"
    joint_names: tuple[str, ...] = ()
    finger_opening: float = FINGER_MAX_OPENING
    collision_geometry: str = "primitives"
    limits: JointLimits = field(init=False)

    def __post_init__(self) -> None:
        if self.variant not in ROBOT_VARIANTS:
            raise ValueError(f"robot variant '{self.variant}' is unknown (choose one of {sorted(ROBOT_VARIANTS)})")
        names = tuple(self.joint_names) or DEFAULT_JOINT_NAMES[self.variant]
        if len(names) != 7 or len(set(names)) != 7 or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"joint_names: expected 7 distinct non-empty names, got {list(names)}")
        if not 0.0 <= self.finger_opening <= FINGER_MAX_OPENING:
            raise ValueError(f"finger_opening: {self.finger_opening} m is outside [0, {FINGER_MAX_OPENING}]")
        if self.collision_geometry not in ("primitives", "meshes"):
            raise ValueError(f"collision_geometry: '{self.collision_geometry}' is not 'primitives' or 'meshes'")
        object.__setattr__(self, "joint_names", names)
        object.__setattr__(self, "limits", ROBOT_VARIANTS[self.variant])

    def arm_positions(self, names: Sequence[str], positions: Sequence[float], field_name: str = "joint_state"
                      ) -> np.ndarray:
        """The 7 arm positions in URDF order from a named joint state (any order, extra joints ignored)."""
        names = list(names)
        positions = np.asarray(positions, dtype=float)
        if positions.ndim != 1 or len(names) != len(positions):
            raise ValueError(f"{field_name}: {len(names)} names but {positions.size} positions")
        index = {name: i for i, name in enumerate(names)}
        missing = [name for name in self.joint_names if name not in index]
        if missing:
            raise ValueError(f"{field_name}.name: missing arm joint(s) {missing} (have {names}; expected the "
                             f"{self.variant} names {list(self.joint_names)})")
        q = positions[[index[name] for name in self.joint_names]]
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{field_name}.position: non-finite arm joint positions {q.tolist()}")
        return q


@dataclass
class FrankaModel:
    """Pinocchio arm model (7 DoF, fingers locked) with its collision geometry and the tool frame."""

    description: FrankaDescription
    model: pin.Model
    collision_model: pin.GeometryModel
    tool_frame_id: int
    paths: FrankaPaths

    def tool_pose(self, q: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """4x4 pose of the tool frame in the robot base frame (panda_link0) at joint positions q (URDF order)."""
        import pinocchio as pin

        data = self.model.createData() if data is None else data
        pin.framesForwardKinematics(self.model, data, np.asarray(q, dtype=float))
        return data.oMf[self.tool_frame_id].homogeneous.copy()

    def tool_positions(self, q_path: np.ndarray) -> np.ndarray:
        """(N, 3) tool positions along a joint path (N, 7)."""
        data = self.model.createData()
        return np.array([self.tool_pose(q, data)[:3, 3] for q in np.asarray(q_path, dtype=float)]).reshape(-1, 3)

    def tool_linear_jacobian(self, q: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """(3, 7): the tool frame origin's velocity in the base frame per joint velocity, at q."""
        import pinocchio as pin

        data = self.model.createData() if data is None else data
        return pin.computeFrameJacobian(self.model, data, np.asarray(q, dtype=float), self.tool_frame_id,
                                        pin.LOCAL_WORLD_ALIGNED)[:3]

    def frame_pose(self, frame: str, q: np.ndarray) -> np.ndarray:
        import pinocchio as pin

        if not self.model.existFrame(frame):
            raise ValueError(f"frame '{frame}' is not in the Franka model")
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, np.asarray(q, dtype=float))
        return data.oMf[self.model.getFrameId(frame)].homogeneous.copy()


def tool_placement_in_hand() -> np.ndarray:
    """4x4 transform panda_hand -> kalm_tool (pure translation along z)."""
    placement = np.eye(4)
    placement[2, 3] = TOOL_OFFSET_FROM_HAND
    return placement


def merge_capsules(geometry: pin.GeometryModel, tolerance: float = 1e-4) -> pin.GeometryModel:
    """Replace each cylinder capped by two spheres of its radius by one coal capsule (the same solid).

    URDF has no capsule, so panda_collision.urdf spells each link's capsule as a cylinder plus two end spheres;
    one capsule is one collision object instead of three, which makes every check about 3x cheaper. `tolerance`
    (m) is how far a cap may sit from the cylinder's end: the URDF writes pi/2 as 1.57, which puts some caps
    0.06 mm off.
    """
    import coal
    import pinocchio as pin

    objects = list(geometry.geometryObjects)
    merged_spheres: set[int] = set()
    capsules: dict[int, object] = {}
    for index, cylinder in enumerate(objects):
        if not isinstance(cylinder.geometry, coal.Cylinder):
            continue
        radius, half = cylinder.geometry.radius, cylinder.geometry.halfLength
        axis = cylinder.placement.rotation[:, 2]
        ends = [cylinder.placement.translation + sign * half * axis for sign in (1.0, -1.0)]
        caps = [next((i for i, s in enumerate(objects)
                      if i not in merged_spheres and isinstance(s.geometry, coal.Sphere)
                      and s.parentJoint == cylinder.parentJoint and s.parentFrame == cylinder.parentFrame
                      and abs(s.geometry.radius - radius) < tolerance
                      and np.linalg.norm(s.placement.translation - end) < tolerance), None) for end in ends]
        if None not in caps:
            merged_spheres.update(caps)
            capsules[index] = coal.Capsule(radius, 2 * half)
    result = pin.GeometryModel()
    for index, obj in enumerate(objects):
        if index in merged_spheres:
            continue
        shape = capsules.get(index, obj.geometry)
        result.addGeometryObject(pin.GeometryObject(obj.name, obj.parentJoint, obj.parentFrame, obj.placement, shape))
    return result


def load_franka(description: FrankaDescription | None = None) -> FrankaModel:
    """Build the 7-DoF Pinocchio model, its collision model and the tool frame for `description`.

    The fingers are locked at `description.finger_opening`; the model's joint limits (position, velocity) are
    replaced by the variant's published limits.
    """
    import pinocchio as pin

    description = description or FrankaDescription()
    paths = franka_paths()
    urdf = paths.collision_urdf if description.collision_geometry == "primitives" else paths.urdf
    full_model = pin.buildModelFromUrdf(str(urdf))
    full_collision = pin.buildGeomFromUrdf(full_model, str(urdf), pin.GeometryType.COLLISION,
                                           package_dirs=[str(paths.share_dir)])
    reference = pin.neutral(full_model)
    for finger in URDF_FINGER_JOINTS:
        reference[full_model.joints[full_model.getJointId(finger)].idx_q] = description.finger_opening
    locked = [full_model.getJointId(name) for name in URDF_FINGER_JOINTS]
    model, collision_model = pin.buildReducedModel(full_model, full_collision, locked, reference)
    if description.collision_geometry == "primitives":
        collision_model = merge_capsules(collision_model)
    if tuple(model.names[1:]) != URDF_ARM_JOINTS:
        raise RuntimeError(f"unexpected joints in {urdf}: {list(model.names[1:])}")
    model.lowerPositionLimit = description.limits.lower.copy()
    model.upperPositionLimit = description.limits.upper.copy()
    model.velocityLimit = description.limits.velocity.copy()

    hand_id = model.getFrameId(TOOL_PARENT_FRAME)
    hand = model.frames[hand_id]
    placement = hand.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, TOOL_OFFSET_FROM_HAND]))
    tool_frame_id = model.addFrame(pin.Frame(TOOL_FRAME, hand.parentJoint, hand_id, placement,
                                             pin.FrameType.OP_FRAME))
    collision_model.addAllCollisionPairs()
    pin.removeCollisionPairs(model, collision_model, str(paths.srdf))
    return FrankaModel(description=description, model=model, collision_model=collision_model,
                       tool_frame_id=tool_frame_id, paths=paths)
