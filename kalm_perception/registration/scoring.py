"""The image-based score of a placement:

    confirmed fraction (predicted points the camera sees at their depth, in their colour)
    - free-space violation (predicted points where the camera sees something farther away).

The free-space term is what rejects flips of box-like parts that still fit geometrically. With
`colour_gain_limit` a placement's colours are matched up to a per-channel gain fitted to what it covers (a light
unlike the demos'; the detector's retry, `KeypointDetector.register_lit`).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import minimum_filter

from kalm_perception.geometry import RGBDFrame, in_image, invert, project, transform_points
from kalm_perception.registration.clouds import ObjectCloud
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.yaw import angle_between

Scored = tuple[float, float, float, np.ndarray]  # (score, coverage, violation, T) of a placement

class SceneScorer:
    """Scores a reference->scene transform against the depth and colour images of one frame.

    Each reference point that projects into the image is confirmed (the camera sees a surface of similar colour
    at its depth), occluded (something nearer hides it: neutral), or a free-space violation (the camera sees
    past it). score = confirmed fraction - free_space_weight * violation fraction.
    """

    def __init__(self, frame: RGBDFrame, config: RegistrationConfig) -> None:
        self.frame = frame
        self.config = config
        self.scoring = config.scoring
        self.T_cam_world = invert(frame.T_world_cam)
        self.rgb = frame.rgb.astype(np.float32) / 255.0
        # flat copies for `many`: one gather per array instead of 2-D fancy indexing
        self._flat_depth = np.ascontiguousarray(frame.depth, dtype=np.float32).ravel()
        self._flat_rgb = self.rgb.reshape(-1, 3)
        self._scored: dict[tuple[int, bytes], tuple[ObjectCloud, tuple[float, float, float]]] = {}

    def many(self, points: np.ndarray, colors: np.ndarray, transforms: np.ndarray, margin: float) -> np.ndarray:
        """Scores of (H, 4, 4) transforms of (N, 3) points at once (the coarse search), shape (H,); `margin` is
        the depth agreement, wider than the fine one since grid cells are a few centimetres off."""
        R = (self.T_cam_world[:3, :3] @ transforms[:, :3, :3]).astype(np.float32)
        t = (transforms[:, :3, 3] @ self.T_cam_world[:3, :3].T + self.T_cam_world[:3, 3]).astype(np.float32)
        camera_points = points.astype(np.float32) @ R.transpose(0, 2, 1) + t[:, None, :]  # batched BLAS
        z = camera_points[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(self.frame.K[0, 0] * camera_points[..., 0] / z + self.frame.K[0, 2])
            v = np.rint(self.frame.K[1, 1] * camera_points[..., 1] / z + self.frame.K[1, 2])
        height, width = self.frame.shape
        inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        flat = np.where(inside, v * width + u, 0).astype(np.intp)
        seen = self._flat_depth[flat]
        behind = inside & (~np.isfinite(seen) | (seen > z + margin))
        at_depth = inside & (np.abs(seen - z) <= margin)  # NaN (no depth) compares False
        # colour is checked only where the depth agrees (the rest cannot be confirmed anyway)
        hits = np.nonzero(at_depth)
        confirmed = np.zeros_like(at_depth)
        seen, expected = self._flat_rgb[flat[hits]], colors.astype(np.float32)[hits[1]]
        if self.scoring.colour_gain_limit > 0:
            expected = expected * colour_gains(seen, expected, hits[0], len(transforms),
                                               self.scoring.colour_gain_limit)[hits[0]]
        confirmed[hits] = colours_agree(seen, expected, self.scoring.colour_tolerance,
                                        self.scoring.hue_tolerance_deg)
        inside_count = inside.sum(axis=1)
        count = np.maximum(inside_count, 1)
        score = confirmed.sum(axis=1) / count - self.scoring.free_space_weight * behind.sum(axis=1) / count
        return np.where(inside_count >= 0.2 * len(points), score, -1.0)

    def __call__(self, source: ObjectCloud, T: np.ndarray) -> tuple[float, float, float]:
        """(score, coverage, violation) of one transform, over the reference points the camera would see if the
        object stood there: a fused reference has faces no single view shows (seen from above, most of it), and
        counting those as unconfirmed scored a right placement under the thresholds. Remembered per (cloud,
        transform): a search scores a fifth of its placements twice (a hypothesis, then as an ICP's start)."""
        key = (id(source), np.asarray(T, dtype=float).tobytes())
        if key not in self._scored:  # the entry holds `source`, so its id is not reused while this scorer lives
            self._scored[key] = (source, self._score(source, T))
        return self._scored[key][1]

    def _score(self, source: ObjectCloud, T: np.ndarray) -> tuple[float, float, float]:
        camera_points = transform_points(self.T_cam_world, transform_points(T, source.points))
        uv = project(camera_points, self.frame.K)
        inside = in_image(self.frame, uv) & (camera_points[:, 2] > 0)
        if inside.sum() < 0.2 * len(source.points):
            return -1.0, 0.0, 1.0
        pixels = np.rint(uv[inside]).astype(int)
        predicted = camera_points[inside, 2]
        facing = ~self_occluded(pixels, predicted, self.frame, self.config)
        pixels, predicted, colors = pixels[facing], predicted[facing], source.colors[inside][facing]
        seen = self.frame.depth[pixels[:, 1], pixels[:, 0]]
        margin = self.scoring.free_space_margin
        behind = ~np.isfinite(seen) | (seen > predicted + margin)
        at_depth = np.isfinite(seen) & (np.abs(seen - predicted) <= margin)
        seen_colors = self.rgb[pixels[:, 1], pixels[:, 0]]
        if self.scoring.colour_gain_limit > 0 and at_depth.any():
            colors = colors * colour_gains(seen_colors[at_depth], colors[at_depth], np.zeros(int(at_depth.sum()), int),
                                           1, self.scoring.colour_gain_limit)[0]
        confirmed = at_depth & colours_agree(seen_colors, colors, self.scoring.colour_tolerance,
                                             self.scoring.hue_tolerance_deg)
        coverage, violation = float(confirmed.mean()), float(behind.mean())
        return coverage - self.scoring.free_space_weight * violation, coverage, violation


def hue(colors: np.ndarray, min_saturation: float = 0.15, min_value: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Hue angle (rad) of (N, 3) colours ([0, 1]), and whether it means anything (saturated and bright enough):
    the angle in the opponent-colour plane (r - (g + b) / 2, sqrt(3) / 2 (g - b))."""
    a = colors[:, 0] - 0.5 * (colors[:, 1] + colors[:, 2])
    b = 0.8660254 * (colors[:, 1] - colors[:, 2])
    value = colors.max(axis=1)
    saturation = np.hypot(a, b) / np.maximum(value, 1e-6)
    return np.arctan2(b, a), (saturation >= min_saturation) & (value >= min_value)


def colours_agree(seen: np.ndarray, expected: np.ndarray, rgb_tolerance: float, hue_tolerance_deg: float
                  ) -> np.ndarray:
    """Whether (N, 3) seen colours ([0, 1]) match the expected ones: close in RGB, or both saturated with hues
    within `hue_tolerance_deg`: shading, a headlight's highlight and a lit face's clipping change brightness and
    saturation, not hue, so a face lit far brighter than the demos saw it (a top face seen from above) still
    agrees where the RGB rule alone does not."""
    difference = seen - expected
    agree = np.einsum("nc,nc->n", difference, difference) < rgb_tolerance ** 2
    if hue_tolerance_deg <= 0:
        return agree
    rest = np.flatnonzero(~agree)  # the hue only where RGB disagrees
    seen_hue, seen_coloured = hue(seen[rest])
    expected_hue, expected_coloured = hue(expected[rest])
    agree[rest] = seen_coloured & expected_coloured & (angle_between(seen_hue, expected_hue)
                                                        < np.radians(hue_tolerance_deg))
    return agree


def colour_gains(seen: np.ndarray, expected: np.ndarray, group: np.ndarray, groups: int, limit: float
                 ) -> np.ndarray:
    """(groups, 3) per-channel gains that best carry the `expected` colours onto the `seen` ones (least squares,
    each row of the (M, 3) pairs in its `group`), within [1 / limit, limit]: a room's light, dimmed, brighter or
    warmer, scales each channel of the object's colours alike (von Kries), so a placement is judged by its colours
    up to that scaling."""
    gains = np.ones((groups, 3), dtype=np.float32)
    for channel in range(3):
        num = np.bincount(group, weights=seen[:, channel] * expected[:, channel], minlength=groups)
        den = np.bincount(group, weights=expected[:, channel] ** 2, minlength=groups)
        gains[:, channel] = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 1.0)
    return np.clip(gains, 1.0 / limit, limit)


def self_occluded(pixels: np.ndarray, depth: np.ndarray, frame: RGBDFrame, config: RegistrationConfig
                  ) -> np.ndarray:
    """Which projected reference points lie behind the reference's own nearer surface (a z-buffer of the
    points themselves, each pixel taking the nearest depth within the points' projected spacing, so the gaps
    between a near face's points do not show the far face through them)."""
    if len(depth) == 0:
        return np.zeros(0, dtype=bool)
    low = pixels.min(axis=0)
    local = pixels - low  # the z-buffer spans the points' bounding box only
    width, height = local.max(axis=0) + 1
    flat = local[:, 1] * width + local[:, 0]
    nearest = np.full(height * width, np.inf)
    np.minimum.at(nearest, flat, depth)
    spacing = frame.K[0, 0] * config.cloud.voxel / max(float(np.median(depth)), 1e-3)
    radius = int(np.clip(np.ceil(spacing), 1, 4))
    nearest = minimum_filter(nearest.reshape(height, width), size=2 * radius + 1, mode="nearest").ravel()
    return depth > nearest[flat] + config.scoring.self_occlusion_margin


def better(scorer: SceneScorer, source: ObjectCloud, refined: np.ndarray, start: np.ndarray
           ) -> Scored:
    """(score, coverage, violation, T) of the ICP result, or of its start when ICP lost the image's support
    (score lower by more than `icp_score_drop`): at grazing views ICP can slide a correct placement off the
    silhouette the image confirms. Small drops are kept: ICP's fit to the geometry is the finer one."""
    after, before = (*scorer(source, refined), refined), (*scorer(source, start), start)
    return before if after[0] < before[0] - scorer.config.refine.icp_score_drop else after
