"""Scene randomisation by seed: object pose on the table, scene-camera pose, lighting, depth noise.

Everything random about a scene is drawn here, from `numpy.random.default_rng(seed)` in a fixed order, into a
frozen `SceneSample`; the cell applies a sample without drawing anything itself. Same seed, same scene.

Camera ranges are the paper's Meta-World protocol: the scene camera looks at the object from elevation in
[0, pi/2], azimuth in [-pi/2, pi/2] (0 = facing the object's front, i.e. from the robot's side) and distance in
[1.5, 2] m. Views in which the robot hides the object's keypoint are redrawn (the paper excludes them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kalm_cell.sim.tasks import TaskSpec


@dataclass(frozen=True)
class RandomizationConfig:
    object_pose: bool = True
    camera_pose: bool = True
    elevation_range: tuple[float, float] = (0.0, np.pi / 2)
    azimuth_range: tuple[float, float] = (-np.pi / 2, np.pi / 2)
    distance_range: tuple[float, float] = (1.5, 2.0)
    lighting: bool = False
    depth_noise: bool = False
    depth_noise_scale: float = 0.002  # m of noise sd at 1 m (grows with depth squared, like a stereo sensor)
    depth_dropout: float = 0.01  # fraction of pixels with no depth when depth_noise is on
    max_camera_draws: int = 50  # redraws allowed to find an unoccluded view

    def __post_init__(self) -> None:
        for name in ("elevation_range", "azimuth_range", "distance_range"):
            low, high = getattr(self, name)
            if not low <= high:
                raise ValueError(f"RandomizationConfig.{name}: low {low} > high {high}")
        if self.distance_range[0] <= 0:
            raise ValueError("RandomizationConfig.distance_range: distances must be > 0")


FIXED_VIEW = (np.radians(35.0), np.radians(35.0), 1.6)  # elevation, azimuth, distance without camera randomisation


BRIGHTNESS_RANGE = (0.4, 1.5)  # every light's intensity times this (issue 26: a room's dimmed and bright lights)
WARM_TINT = (1.0, 0.8, 0.6)    # light colour at the warm end of the colour temperature range (about 3000 K)
COOL_TINT = (0.75, 0.88, 1.0)  # ... and at the cool end (about 9000 K)


def light_tint(temperature: float) -> tuple[float, float, float]:
    """RGB gains of the light for a colour temperature in [-1, 1]: -1 cool, 0 neutral (white), 1 warm."""
    end = np.asarray(WARM_TINT if temperature > 0 else COOL_TINT)
    return tuple(float(v) for v in 1.0 + abs(temperature) * (end - 1.0))


@dataclass(frozen=True)
class LightingSample:
    key_direction: tuple[float, float, float] = (-0.4, 0.4, -1.0)
    key_diffuse: float = 0.5
    fill_diffuse: float = 0.3
    ambient: float = 0.35
    headlight_diffuse: float = 0.4  # the scene's headlight (kalm_cell/sim/scene.py), not drawn: scaled and tinted
    brightness: float = 1.0  # every light's intensity times this
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # every light's RGB gains (`light_tint`)

    def rgb(self, intensity: float) -> np.ndarray:
        """A light's RGB colour for its grey `intensity`, at this sample's brightness and tint."""
        return intensity * self.brightness * np.asarray(self.tint)


@dataclass(frozen=True)
class SceneSample:
    """Everything random about one scene."""

    task: str
    seed: int
    object_xy: tuple[float, float]
    object_yaw: float  # world yaw of the object frame O (rad)
    camera_elevation: float
    camera_azimuth: float
    camera_distance: float
    lighting: LightingSample = field(default_factory=LightingSample)
    depth_noise_scale: float = 0.0
    depth_dropout: float = 0.0


def sample_object_pose(task: TaskSpec, rng: np.random.Generator, config: RandomizationConfig
                       ) -> tuple[tuple[float, float], float]:
    if not config.object_pose:
        return task.nominal_xy, task.nominal_yaw
    offset = rng.uniform(-1.0, 1.0, size=2) * np.asarray(task.xy_range)
    yaw = task.nominal_yaw + rng.uniform(-task.yaw_range, task.yaw_range)
    return (float(task.nominal_xy[0] + offset[0]), float(task.nominal_xy[1] + offset[1])), float(yaw)


def sample_view(rng: np.random.Generator, config: RandomizationConfig) -> tuple[float, float, float]:
    if not config.camera_pose:
        return FIXED_VIEW
    return (float(rng.uniform(*config.elevation_range)), float(rng.uniform(*config.azimuth_range)),
            float(rng.uniform(*config.distance_range)))


def sample_lighting(rng: np.random.Generator, config: RandomizationConfig) -> LightingSample:
    if not config.lighting:
        return LightingSample()
    azimuth = rng.uniform(-np.pi, np.pi)
    tilt = rng.uniform(np.radians(20), np.radians(70))  # angle of the key light from vertical
    direction = (np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt))
    key, fill, ambient = rng.uniform(0.25, 0.75), rng.uniform(0.1, 0.4), rng.uniform(0.2, 0.5)
    return LightingSample(key_direction=tuple(float(v) for v in direction), key_diffuse=float(key),
                          fill_diffuse=float(fill), ambient=float(ambient),
                          brightness=float(rng.uniform(*BRIGHTNESS_RANGE)),
                          tint=light_tint(float(rng.uniform(-1.0, 1.0))))


@dataclass(frozen=True)
class Perturbation:
    """A nudge of the object on the table during a trial: a planar offset (m, world frame) and a turn (rad)
    about the object's vertical axis through its frame's origin."""

    dx: float
    dy: float
    dyaw: float

    @property
    def distance(self) -> float:
        return float(np.hypot(self.dx, self.dy))


def random_perturbation(seed: int, distance: tuple[float, float] = (0.05, 0.10),
                        turn_deg: tuple[float, float] = (10.0, 30.0)) -> Perturbation:
    """A nudge `distance` m in a uniformly random direction and a turn of `turn_deg` deg either way, from `seed`."""
    rng = np.random.default_rng(seed)
    length, heading = rng.uniform(*distance), rng.uniform(-np.pi, np.pi)
    turn = np.radians(rng.uniform(*turn_deg)) * rng.choice((-1.0, 1.0))
    return Perturbation(float(length * np.cos(heading)), float(length * np.sin(heading)), float(turn))


def camera_position(object_xy: tuple[float, float], object_yaw: float, target_height: float,
                    elevation: float, azimuth: float, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look-at target) in the world for a view around the object's front."""
    target = np.array([object_xy[0], object_xy[1], target_height])
    front = np.array([np.sin(object_yaw), -np.cos(object_yaw), 0.0])  # O's -y axis in the world
    side = np.cross([0.0, 0.0, 1.0], front)
    horizontal = np.cos(azimuth) * front + np.sin(azimuth) * side
    offset = distance * (np.cos(elevation) * horizontal + np.sin(elevation) * np.array([0.0, 0.0, 1.0]))
    return target + offset, target


def object_front(object_yaw: float) -> np.ndarray:
    return np.array([np.sin(object_yaw), -np.cos(object_yaw), 0.0])


def draw_scene(task: TaskSpec, seed: int, config: RandomizationConfig,
               view_is_clear: Callable[[SceneSample], bool] | None = None) -> SceneSample:
    """The scene of `seed`: object pose, lighting, depth noise, then views until `view_is_clear` accepts one.

    Raises ValueError when no clear view is found in `config.max_camera_draws` draws.
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    object_xy, object_yaw = sample_object_pose(task, rng, config)
    lighting = sample_lighting(rng, config)
    noise = (config.depth_noise_scale, config.depth_dropout) if config.depth_noise else (0.0, 0.0)
    for _ in range(max(1, config.max_camera_draws)):
        elevation, azimuth, distance = sample_view(rng, config)
        sample = SceneSample(task=task.name, seed=int(seed), object_xy=object_xy, object_yaw=object_yaw,
                             camera_elevation=elevation, camera_azimuth=azimuth, camera_distance=distance,
                             lighting=lighting, depth_noise_scale=noise[0], depth_dropout=noise[1])
        if view_is_clear is None or view_is_clear(sample):
            return sample
        if not config.camera_pose:
            break
    raise ValueError(f"task {task.name} seed {seed}: no camera view in which the robot does not hide the object "
                     f"after {config.max_camera_draws} draws")


def add_depth_noise(depth: np.ndarray, sample: SceneSample, frame_index: int) -> np.ndarray:
    """Depth with the sample's noise (sd = scale * z^2) and dropout; deterministic per (seed, frame)."""
    if sample.depth_noise_scale <= 0 and sample.depth_dropout <= 0:
        return depth
    rng = np.random.default_rng([sample.seed, frame_index])
    noisy = depth + rng.standard_normal(depth.shape).astype(np.float32) * np.float32(sample.depth_noise_scale) \
        * depth * depth
    noisy[rng.random(depth.shape) < sample.depth_dropout] = np.nan
    return noisy
