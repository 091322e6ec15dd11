"""Point-prompted segmentation: `offline` RGBD region growing and `sam:<checkpoint>` (transformers, local).

Both return scored masks; `filter_masks` then drops low-confidence masks and overlapping ones (NMS by IoU).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kalm_perception.geometry import RGBDFrame


class SegmentationConfigError(ValueError):
    """A segmenter specification that cannot be honoured."""


@dataclass
class ScoredMask:
    mask: np.ndarray   # (H, W) bool
    score: float       # confidence in [0, 1]
    prompt: tuple[int, int]


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def filter_masks(masks: list[ScoredMask], min_score: float = 0.5, iou_threshold: float = 0.7,
                 min_area: int = 30, max_fraction: float = 0.5) -> list[ScoredMask]:
    """Confidence and size filtering, then greedy NMS (highest score first)."""
    kept: list[ScoredMask] = []
    for candidate in sorted(masks, key=lambda m: -m.score):
        area = int(candidate.mask.sum())
        if candidate.score < min_score or area < min_area or area > max_fraction * candidate.mask.size:
            continue
        if all(mask_iou(candidate.mask, other.mask) < iou_threshold for other in kept):
            kept.append(candidate)
    return kept


def depth_normals(points: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals of an organised cloud from image-space gradients (NaN where undefined)."""
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    normals = np.cross(du, dv)
    norm = np.linalg.norm(normals, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return normals / norm


@dataclass(frozen=True)
class GrowingLevel:
    depth_jump: float   # relative depth step between neighbouring pixels that still connects them
    normal_deg: float   # max angle between neighbouring normals
    colour: float       # max RGB distance (0-1 units) between neighbouring pixels


# Fine to coarse; the coarsest joins thin parts (handles, bars) to the body they are mounted on.
DEFAULT_LEVELS = (GrowingLevel(0.01, 20.0, 0.06), GrowingLevel(0.015, 30.0, 0.1), GrowingLevel(0.02, 45.0, 0.16),
                  GrowingLevel(0.04, 70.0, 0.3))


# DBSCAN gives no confidence: object-level masks get a fixed score that passes the default filter.
OBJECT_MASK_SCORE = 0.8


class OfflineSegmenter:
    """Region growing on the pixel graph of an RGBD frame (scipy connected components), at several levels.

    Neighbouring pixels are connected when depth, normal and colour change little; each level is a partition of
    the image. A prompt's mask at a level is its component; its score is the mask's stability: the IoU with the
    prompt's component at the neighbouring levels (as SAM's stability score), so a part that keeps its outline
    when the thresholds change scores high. Each prompt also gets the 3-D object component it lies on (DBSCAN
    above the support plane), with score OBJECT_MASK_SCORE.
    """

    name = "offline"

    def __init__(self, levels: tuple[GrowingLevel, ...] = DEFAULT_LEVELS) -> None:
        self.levels = levels

    def partitions(self, frame: RGBDFrame) -> list[np.ndarray]:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        height, width = frame.shape
        depth = frame.depth
        valid = frame.valid
        normals = depth_normals(frame.points_camera())
        rgb = frame.rgb.astype(np.float32) / 255.0
        index = np.arange(height * width).reshape(height, width)
        labels = []
        for level in self.levels:
            rows, cols = [], []
            for dv, du in ((0, 1), (1, 0)):
                a = (slice(0, height - dv), slice(0, width - du))
                b = (slice(dv, height), slice(du, width))
                ok = valid[a] & valid[b]
                with np.errstate(invalid="ignore"):
                    ok &= np.abs(depth[a] - depth[b]) <= level.depth_jump * np.minimum(depth[a], depth[b])
                    cos = np.sum(normals[a] * normals[b], axis=2)
                    ok &= np.nan_to_num(cos, nan=1.0) >= np.cos(np.radians(level.normal_deg))
                ok &= np.linalg.norm(rgb[a] - rgb[b], axis=2) <= level.colour
                rows.append(index[a][ok])
                cols.append(index[b][ok])
            r, c = np.concatenate(rows), np.concatenate(cols)
            graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(height * width, height * width))
            _, label = connected_components(graph, directed=False)
            label = label.reshape(height, width)
            label[~valid] = -1
            labels.append(label)
        return labels

    def object_labels(self, frame: RGBDFrame) -> np.ndarray:
        """(H, W) 3-D object components: DBSCAN clusters above the support plane (-1 elsewhere)."""
        from scipy.spatial import cKDTree

        from kalm_perception.registration.clouds import scene_cloud
        from kalm_perception.registration.config import RegistrationConfig
        from kalm_perception.registration.scene import clusters, remove_support_planes

        config = RegistrationConfig()
        points, _ = scene_cloud(frame, config)
        keep, _ = remove_support_planes(points, config)
        labels = np.full(frame.shape, -1, dtype=np.int64)
        kept = np.nonzero(keep)[0]
        voxel_label = np.full(len(points), -1, dtype=np.int64)
        for number, group in enumerate(clusters(points[kept], config)):
            voxel_label[kept[group]] = number
        valid = frame.valid
        distance, nearest = cKDTree(points).query(frame.points_world()[valid], distance_upper_bound=config.cloud.voxel)
        found = np.isfinite(distance)
        pixel_labels = np.full(len(found), -1, dtype=np.int64)
        pixel_labels[found] = voxel_label[nearest[found]]
        labels[valid] = pixel_labels
        return labels

    def segment(self, frame: RGBDFrame, prompts: np.ndarray) -> list[ScoredMask]:
        out = self._grown(frame, prompts)
        # Object-level masks: a thin part (a handle a few pixels wide) has no usable 2-D component of its own.
        objects = self.object_labels(frame)
        sizes = np.bincount(objects[objects >= 0].ravel(), minlength=int(objects.max()) + 1)
        for u, v in np.asarray(prompts, dtype=int):
            label = _prompt_label(objects, sizes, u, v, radius=3)
            if label >= 0:
                out.append(ScoredMask(objects == label, OBJECT_MASK_SCORE, (int(u), int(v))))
        return out

    def _grown(self, frame: RGBDFrame, prompts: np.ndarray) -> list[ScoredMask]:
        partitions = self.partitions(frame)
        sizes = [np.bincount(p[p >= 0].ravel(), minlength=int(p.max()) + 1) for p in partitions]
        out = []
        for u, v in np.asarray(prompts, dtype=int):
            masks = [None if (label := _prompt_label(p, size, u, v)) < 0 else p == label
                     for p, size in zip(partitions, sizes, strict=True)]
            for level, mask in enumerate(masks):
                if mask is None:
                    continue
                neighbours = [masks[k] for k in (level - 1, level + 1) if 0 <= k < len(masks) and
                              masks[k] is not None]
                stability = min((mask_iou(mask, other) for other in neighbours), default=0.0)
                out.append(ScoredMask(mask, stability, (int(u), int(v))))
        return out


def _prompt_label(labels: np.ndarray, sizes: np.ndarray, u: int, v: int, radius: int = 2,
                  min_size: int = 20) -> int:
    """The label at the prompt, or, when that component is a speck (a blended edge pixel), the label of the
    nearest pixel in a small window whose component has at least `min_size` pixels."""
    v0, u0 = max(0, v - radius), max(0, u - radius)
    window = labels[v0:v + radius + 1, u0:u + radius + 1]
    dv, du = np.indices(window.shape)
    order = np.argsort((dv + v0 - v) ** 2 + (du + u0 - u) ** 2, axis=None)
    for label in window.ravel()[order]:
        if label >= 0 and sizes[label] >= min_size:
            return int(label)
    return -1


class SamSegmenter:
    """SAM through transformers' SamModel from a local folder, loaded on first use; never downloads.

    Pre- and post-processing follow SAM (longest side to 1024, ImageNet normalisation, zero padding; masks
    upsampled from 256x256 and cropped back), written here because transformers' SamImageProcessor imports
    torchvision, which this project keeps out.
    """

    def __init__(self, checkpoint: str | Path) -> None:
        self.checkpoint = Path(checkpoint)
        self.name = f"sam:{self.checkpoint}"
        if not (self.checkpoint / "config.json").is_file():
            raise SegmentationConfigError(f"sam: '{self.checkpoint}' has no config.json (expected a local "
                                          "transformers SAM folder, e.g. saved with save_pretrained)")
        self._model = None

    def _load(self):
        if self._model is None:
            from transformers import SamModel

            from kalm_runtime.compute import configure_torch

            configure_torch()
            self._model = SamModel.from_pretrained(str(self.checkpoint), local_files_only=True).eval()
        return self._model

    def segment(self, frame: RGBDFrame, prompts: np.ndarray) -> list[ScoredMask]:
        import torch
        import torch.nn.functional as F

        from kalm_perception.features import IMAGENET_MEAN, IMAGENET_STD

        model = self._load()
        size = int(model.config.vision_config.image_size)
        height, width = frame.shape
        scale = size / max(height, width)
        new_h, new_w = int(round(height * scale)), int(round(width * scale))
        image = (frame.rgb.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
        tensor = torch.from_numpy(image).permute(2, 0, 1)[None]
        prompts = np.asarray(prompts, dtype=np.float32)
        with torch.inference_mode():
            tensor = F.interpolate(tensor, (new_h, new_w), mode="bilinear", align_corners=False)
            tensor = F.pad(tensor, (0, size - new_w, 0, size - new_h))
            points = torch.from_numpy(prompts * scale)[None, :, None, :]  # (1, P, 1, 2)
            labels = torch.ones((1, len(prompts), 1), dtype=torch.long)
            output = model(pixel_values=tensor, input_points=points, input_labels=labels, multimask_output=True)
            logits = output.pred_masks[0]  # (P, 3, h, w)
            logits = F.interpolate(logits, (size, size), mode="bilinear", align_corners=False)
            logits = logits[..., :new_h, :new_w]
            logits = F.interpolate(logits, (height, width), mode="bilinear", align_corners=False)
            scores = output.iou_scores[0].clamp(0, 1)  # (P, 3)
        out = []
        for p, (u, v) in enumerate(prompts.astype(int)):
            for k in range(logits.shape[1]):
                out.append(ScoredMask((logits[p, k] > 0).numpy(), float(scores[p, k]), (int(u), int(v))))
        return out


def make_segmenter(spec: str):
    """`offline` (default) or `sam:<local checkpoint dir>`."""
    if spec in ("", "offline"):
        return OfflineSegmenter()
    if spec.startswith("sam:"):
        return SamSegmenter(spec.split(":", 1)[1])
    raise SegmentationConfigError(f"unknown segmenter '{spec}' (expected 'offline' or 'sam:<checkpoint dir>')")
