"""Meta-World scenes for the perception benchmarks: random object poses and cameras, RGBD + ground truth.

A scene renders the task's initial state with the object moved (x, y from Meta-World's own randomisation, yaw
about world z added here) and a free camera in the paper's range around the object: elevation 0-90 deg,
azimuth +-90 deg around the object's front, distance 1.5-2 m. Ground truth comes from the segmentation render:
a pixel's geom gives its body, and a point's body-local coordinates give its true position in any other scene.
Views where the arm hides more than `max_occlusion` of the object are rejected (as in the paper's protocol).
Needs MUJOCO_GL=osmesa (or egl) without a display.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import mujoco  # noqa: E402

from benchmarks.metaworld_bodies import ObjectRoots  # noqa: E402
from kalm_msgs_py.camera import intrinsics_from_fovy  # noqa: E402
from kalm_perception.geometry import RGBDFrame, invert, rigid, rotation_about_z  # noqa: E402

# Meta-World env -> root body of the object (its subtree is "the object"), found from each env's model
OBJECT_ROOTS = ObjectRoots()
NOT_ROBOT = {"world", "tablelink", "RetainingWall", "mocap"}


@dataclass
class SceneParams:
    object_xy: np.ndarray   # Meta-World rand-vec (x, y, z)
    yaw: float              # extra object rotation about world z (rad)
    elevation: float        # deg, 0 = horizontal, 90 = top-down
    azimuth: float          # deg around the object's front (0 = facing the robot side)
    distance: float         # m


@dataclass
class Scene:
    frame: RGBDFrame
    body: np.ndarray        # (H, W) body id per pixel, -1 for background
    object_mask: np.ndarray  # (H, W) bool
    params: SceneParams
    body_poses: dict[int, np.ndarray]  # body id -> 4x4 world pose (object bodies)
    object_origin: np.ndarray


class RejectedLayout(RuntimeError):
    """The env's reset rejects the object layout it was given (`MetaWorldScenes.set_object`)."""


# Draws of the frozen layout in one reset before it counts as rejected: Meta-World's resets that reject a layout
# (box-close: lid and box nearer than 0.25 m; pick-place, push, reach, ...) redraw it in a loop, which with the
# layout frozen would never end.
MAX_LAYOUT_DRAWS = 50


class MetaWorldScenes:
    def __init__(self, task: str, width: int = 320, height: int = 240, max_occlusion: float = 0.3) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.task = task
        env = ALL_V3_ENVIRONMENTS[task]()
        env._partially_observable = False
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.reset()
        self.env = env
        self._layout_draws = 0
        inner, draw = env.unwrapped, env.unwrapped._get_state_rand_vec

        def guarded_draw():
            if inner._freeze_rand_vec:  # a drawn layout would be redrawn
                self._layout_draws += 1
                if self._layout_draws > MAX_LAYOUT_DRAWS:
                    raise RejectedLayout(f"{task}'s reset rejects the layout {np.round(inner._last_rand_vec, 3)}")
            return draw()

        inner._get_state_rand_vec = guarded_draw
        self.model, self.data = env.unwrapped.model, env.unwrapped.data
        self.root = self.model.body(OBJECT_ROOTS[task]).id
        self.object_bodies = {b for b in range(self.model.nbody) if self._in_subtree(b, self.root)}
        robot = [b for b in range(self.model.nbody) if b not in self.object_bodies and
                 self.model.body(b).name not in NOT_ROBOT]
        self.robot_geoms = np.array([g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in robot])
        self.width, self.height = width, height
        self.max_occlusion = max_occlusion
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
        self.model.vis.quality.shadowsize = 0
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 0
        self.base_quat = self.model.body_quat[self.root].copy()
        self.distance_range = (1.5, 2.0)
        headlight = self.model.vis.headlight
        self._lights = (self.model.light_diffuse.copy(), self.model.light_ambient.copy(),
                        self.model.light_specular.copy(), np.array(headlight.ambient), np.array(headlight.diffuse),
                        np.array(headlight.specular))

    def set_lighting(self, brightness: float = 1.0, tint: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> None:
        """Every light (and the headlight) at `brightness` times its own intensity, coloured by `tint` (RGB gains,
        `kalm_cell.sim.randomization.light_tint`); (1, white) is the task's own light."""
        gains = brightness * np.asarray(tint)
        diffuse, ambient, specular, *head = self._lights
        self.model.light_diffuse[:] = diffuse * gains
        self.model.light_ambient[:] = ambient * gains
        self.model.light_specular[:] = specular * gains
        headlight = self.model.vis.headlight
        for target, value in zip((headlight.ambient, headlight.diffuse, headlight.specular), head, strict=True):
            target[:] = value * gains

    def object_vertices(self) -> np.ndarray:
        """World vertices of the object's visible meshes in the current state."""
        vertices = []
        for g in range(self.model.ngeom):
            if self.model.geom_bodyid[g] not in self.object_bodies or self.model.geom_rgba[g, 3] == 0 or \
                    self.model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH or self.model.geom_group[g] > 2:
                continue
            mesh = self.model.geom_dataid[g]
            start = self.model.mesh_vertadr[mesh]
            local = self.model.mesh_vert[start: start + self.model.mesh_vertnum[mesh]]
            vertices.append(local @ self.data.geom_xmat[g].reshape(3, 3).T + self.data.geom_xpos[g])
        return np.concatenate(vertices) if vertices else np.zeros((0, 3))

    def yaw_symmetry(self, tolerance: float = 0.001) -> tuple[int, np.ndarray]:
        """The object's true symmetry under yaw, from its meshes: the order (4: quarter turns, 2: the half turn,
        1: none) about the vertical axis through its footprint's middle, and a point of that axis in the root
        body's frame. A turn qualifies when every turned vertex lands within `tolerance` of a vertex: Meta-World's
        top-down button box is 4-fold to 0.3 mm, and no detector can tell its quarter turns apart."""
        from scipy.spatial import cKDTree

        vertices = self.object_vertices()
        if len(vertices) == 0:
            return 1, np.zeros(3)
        middle = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
        tree = cKDTree(vertices)

        def fits(degrees: float) -> bool:
            turned = (vertices - middle) @ rotation_about_z(np.radians(degrees)).T + middle
            return bool(tree.query(turned)[0].max() <= tolerance)

        order = 4 if fits(90) and fits(270) else 2 if fits(180) else 1
        root = rigid(self.data.xmat[self.root].reshape(3, 3).copy(), self.data.xpos[self.root].copy())
        return order, root[:3, :3].T @ (middle - root[:3, 3])

    def _in_subtree(self, body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = int(self.model.body_parentid[body])
        return False

    def close(self) -> None:
        self.renderer.close()

    def sample(self, rng: np.random.Generator, yaw_range: float = np.radians(45)) -> SceneParams:
        space = self.env._random_reset_space
        return SceneParams(object_xy=rng.uniform(space.low, space.high), yaw=float(rng.uniform(-yaw_range, yaw_range)),
                           elevation=float(rng.uniform(0, 90)), azimuth=float(rng.uniform(-90, 90)),
                           distance=float(rng.uniform(*self.distance_range)))

    def set_object(self, params: SceneParams) -> None:
        """The object at `params`' layout and yaw; RejectedLayout where the env's reset rejects the layout (it
        would redraw a frozen layout for ever: `MAX_LAYOUT_DRAWS`)."""
        self.env._last_rand_vec = np.asarray(params.object_xy, dtype=float)
        self.env._freeze_rand_vec = True
        self.model.body_quat[self.root] = self.base_quat
        self._layout_draws = 0
        self.env.reset()
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, np.array([0.0, 0.0, 1.0]), params.yaw)
        combined = np.zeros(4)
        mujoco.mju_mulQuat(combined, quat, self.base_quat)
        self.model.body_quat[self.root] = combined
        mujoco.mj_forward(self.model, self.data)

    def object_centre(self) -> np.ndarray:
        return self.data.xpos[self.root].copy()

    def render(self, params: SceneParams) -> Scene | None:
        """Render one scene, or None when the arm hides too much of the object, it is out of view, or the env
        rejects the layout (`RejectedLayout`)."""
        try:
            self.set_object(params)
        except RejectedLayout:
            return None
        centre = self.object_centre() + np.array([0.0, 0.0, 0.08])
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.lookat[:] = centre
        camera.distance = params.distance
        camera.elevation = -params.elevation
        camera.azimuth = 90.0 + params.azimuth + np.degrees(params.yaw)  # front of the object faces -y
        rgb = self._render(camera, "rgb")
        depth = self._render(camera, "depth").astype(np.float32)
        seg = self._render(camera, "seg")
        body = self._bodies(seg)
        object_mask = np.isin(body, list(self.object_bodies))
        alpha = self.model.geom_rgba[self.robot_geoms, 3].copy()
        self.model.geom_rgba[self.robot_geoms, 3] = 0.0
        unoccluded = np.isin(self._bodies(self._render(camera, "seg")), list(self.object_bodies)).sum()
        self.model.geom_rgba[self.robot_geoms, 3] = alpha
        if object_mask.sum() < 200 or object_mask.sum() < (1 - self.max_occlusion) * unoccluded:
            return None
        depth[(depth <= 0) | (depth > 10)] = np.nan
        frame = RGBDFrame(rgb, depth, self.intrinsics(), self.camera_pose(camera), name=f"{self.task} view")
        poses = {b: rigid(self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy())
                 for b in self.object_bodies}
        return Scene(frame, body, object_mask, params, poses, self.object_centre())

    def _render(self, camera: mujoco.MjvCamera, kind: str) -> np.ndarray:
        renderer = self.renderer
        renderer.disable_depth_rendering()
        renderer.disable_segmentation_rendering()
        if kind == "depth":
            renderer.enable_depth_rendering()
        elif kind == "seg":
            renderer.enable_segmentation_rendering()
        renderer.update_scene(self.data, camera, self.option)
        out = renderer.render().copy()
        renderer.disable_depth_rendering()
        renderer.disable_segmentation_rendering()
        return out

    def _bodies(self, seg: np.ndarray) -> np.ndarray:
        ids, types = seg[..., 0], seg[..., 1]
        body = np.full(ids.shape, -1, dtype=int)
        geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        body[geom] = self.model.geom_bodyid[ids[geom]]
        return body

    def intrinsics(self) -> np.ndarray:
        return intrinsics_from_fovy(self.model.vis.global_.fovy, self.width, self.height).matrix

    def camera_pose(self, camera: mujoco.MjvCamera) -> np.ndarray:
        """Optical-frame pose (x right, y down, z forward) of the free camera as rendered."""
        gl = self.renderer.scene.camera
        position = np.mean([np.array(c.pos) for c in gl], axis=0)
        forward = np.array(gl[0].forward)
        up = np.array(gl[0].up)
        z = forward / np.linalg.norm(forward)
        y = -up / np.linalg.norm(up)
        x = np.cross(y, z)
        return rigid(np.stack([x, y, z], axis=1), position)


def add_occluder(frame: RGBDFrame, target: np.ndarray, size: float, offset: np.ndarray, gap: float = 0.3
                 ) -> RGBDFrame:
    """`frame` with a grey square plate of side `size` (m), facing the camera `gap` (m) in front of the world point
    `target`, shifted by `offset` (2,) plate sides sideways and up in the image: what a box or a person's arm
    between the camera and the object shows (a nearer surface, neither the object's colour nor its depth)."""
    camera = invert(frame.T_world_cam)[:3, :3] @ target + invert(frame.T_world_cam)[:3, 3]
    depth = float(np.linalg.norm(camera)) - gap
    centre = camera / np.linalg.norm(camera) * depth + np.array([*np.asarray(offset) * size, 0.0])
    u, v = (frame.K @ (centre / centre[2]))[:2]
    half = frame.K[0, 0] * size / 2 / centre[2]
    height, width = frame.shape
    rows = slice(int(max(0, v - half)), int(min(height, v + half)))
    columns = slice(int(max(0, u - half)), int(min(width, u + half)))
    rgb, depths = frame.rgb.copy(), frame.depth.copy()
    rgb[rows, columns] = 118
    depths[rows, columns] = centre[2]
    return RGBDFrame(rgb, depths, frame.K, frame.T_world_cam, name=f"{frame.name} occluded")


def ground_truth_local(scene: Scene, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body ids and body-local coordinates of the 3-D points at reference pixels ((N, 2) int (u, v))."""
    pixels = np.asarray(pixels, dtype=int)
    points = scene.frame.points_world()[pixels[:, 1], pixels[:, 0]]
    bodies = scene.body[pixels[:, 1], pixels[:, 0]]
    local = np.full_like(points, np.nan)
    for index, body in enumerate(bodies):
        if body in scene.body_poses:
            T = scene.body_poses[body]
            local[index] = T[:3, :3].T @ (points[index] - T[:3, 3])
    return bodies, local


def ground_truth_world(scene: Scene, bodies: np.ndarray, local: np.ndarray) -> np.ndarray:
    out = np.full_like(local, np.nan)
    for index, body in enumerate(bodies):
        if body in scene.body_poses:
            T = scene.body_poses[body]
            out[index] = T[:3, :3] @ local[index] + T[:3, 3]
    return out


def symmetric_truths(scene: Scene, root: int, truth: np.ndarray, order: int, axis_local: np.ndarray
                     ) -> list[np.ndarray]:
    """`truth` and its images under the object's own yaw symmetry (`MetaWorldScenes.yaw_symmetry`): for a
    symmetric object each is as right as the other, since nothing in the scene tells them apart."""
    T = scene.body_poses[root]
    pivot = T[:3, :3] @ axis_local + T[:3, 3]
    return [(truth - pivot) @ rotation_about_z(2 * np.pi * k / order).T + pivot for k in range(order)]
