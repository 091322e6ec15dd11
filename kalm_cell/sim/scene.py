"""Assemble the MuJoCo scene: table, lights, scene camera, one Meta-World object, and the Franka.

World frame = the robot base frame (panda_link0), table top at z = 0. The object's root body `object` is placed
per reset by writing `model.body_pos/quat` (no recompilation); the scene camera likewise (`model.cam_pos/quat`).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from kalm_cell.sim.franka import franka_spec
from kalm_cell.sim.tasks import ObjectModel
from kalm_planner.description import FrankaDescription

OBJECT_BODY = "object"
SCENE_CAMERA = "scene_camera"
IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480
SCENE_CAMERA_FOVY = 42.5  # degrees: RealSense D435 colour at 640x480 (fy ~ 616 px)
TABLE_TOP_HALF_SIZE = (0.65, 0.8)  # m
TABLE_CENTRE_X = 0.45
LIGHTS = ("key_light", "fill_light")


class MetaWorldAssetsMissing(FileNotFoundError):
    """The metaworld package (object models used as data) is not installed."""


def metaworld_assets() -> Path:
    try:
        import metaworld
    except ImportError:
        raise MetaWorldAssetsMissing("the 'metaworld' package is not installed: its object models are the sim "
                                     "cell's objects (run `make setup`)") from None
    assets = Path(metaworld.__file__).resolve().parent / "assets"
    if not (assets / "objects" / "assets").is_dir():
        raise MetaWorldAssetsMissing(f"metaworld is installed but has no object assets under {assets}")
    return assets


def _scene_xml(obj: ObjectModel, assets: Path) -> str:
    objects = assets / "objects"
    dependencies = objects / "assets" / f"{obj.name}_dependencies.xml"
    body = objects / "assets" / f"{obj.name}.xml"
    for path in (dependencies, body):
        if not path.is_file():
            raise MetaWorldAssetsMissing(f"missing Meta-World object file {path}")
    half_x, half_y = TABLE_TOP_HALF_SIZE
    euler = " ".join(str(v) for v in obj.mount_euler)
    # Meta-World's files resolve meshes and textures relative to objects/ ("../objects/meshes/...").
    return f"""
<mujoco model="kalm_cell_{obj.name}">
  <compiler angle="radian" meshdir="{objects}" texturedir="{objects}" inertiagrouprange="4 5"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <include file="{dependencies}"/>
  <visual>
    <global offwidth="{IMAGE_WIDTH}" offheight="{IMAGE_HEIGHT}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
    <map znear="0.01" zfar="50"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1=".55 .56 .58" rgb2=".3 .3 .32" width="32" height="32"/>
    <texture name="kalm_table_wood" type="cube" file="{assets / 'textures' / 'wood2.png'}"/>
    <texture name="kalm_floor" type="2d" file="{assets / 'textures' / 'floor2.png'}"/>
    <material name="kalm_table" texture="kalm_table_wood" shininess=".2" specular="0.2"/>
    <material name="kalm_floor" texture="kalm_floor" texrepeat="8 8" shininess=".1"/>
  </asset>
  <worldbody>
    <light name="key_light" directional="true" pos="1 -1 2" dir="-0.4 0.4 -1" diffuse=".5 .5 .5"
           specular=".2 .2 .2" castshadow="false"/>
    <light name="fill_light" directional="true" pos="-1 1 2" dir="0.4 -0.2 -1" diffuse=".3 .3 .3"
           specular=".1 .1 .1" castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 -0.75" material="kalm_floor" group="1"/>
    <geom name="table" type="box" size="{half_x} {half_y} 0.02" pos="{TABLE_CENTRE_X} 0 -0.02"
          material="kalm_table" group="1" friction="1 0.005 0.0001"/>
    <camera name="{SCENE_CAMERA}" pos="-0.6 0 1.2" xyaxes="0 -1 0 0.6 0 0.8" fovy="{SCENE_CAMERA_FOVY}"/>
    <body name="{OBJECT_BODY}" pos="0.6 0 0">
      <body name="object_mount" pos="0 0 {obj.mount_height}" euler="{euler}">
        <include file="{body}"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def scene_spec(obj: ObjectModel, description: FrankaDescription | None = None) -> mujoco.MjSpec:
    """Scene with `obj` and the Franka at the origin."""
    spec = mujoco.MjSpec.from_string(_scene_xml(obj, metaworld_assets()))
    joint = spec.joint(obj.joint)
    joint.range = list(obj.joint_range)
    joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    for site, body, position in obj.sites:
        spec.body(body).add_site(name=site, pos=list(position), size=[0.005, 0, 0], group=4)
    robot = franka_spec(description)
    spec.attach(robot, frame=spec.worldbody.add_frame(pos=[0, 0, 0]), prefix="")
    return spec


@lru_cache(maxsize=8)
def _compiled(obj: ObjectModel, variant: str) -> mujoco.MjModel:
    return scene_spec(obj, FrankaDescription(variant=variant)).compile()


def build_model(obj: ObjectModel, description: FrankaDescription | None = None) -> mujoco.MjModel:
    """A fresh copy of the compiled scene model (compiled once per object and robot variant)."""
    import copy

    return copy.deepcopy(_compiled(obj, (description or FrankaDescription()).variant))


def yaw_quaternion(yaw: float) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternion of a rotation by `yaw` about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
