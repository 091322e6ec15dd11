"""Region proposal: which grid cells of the seeding frame hold the task-relevant part, and which mask to keep.

Backends:
- `offline` (default): grounded in the seeding demo. The end-effector path is projected into the first frame; the
  contact is where the gripper closes or, if it never does, where the path comes nearest to the scene (away from
  the gripper's own start). The contact's cell is proposed (wider rings on later rounds); the same cue picks the
  mask.
- `openai:<model>`: any OpenAI-compatible endpoint (base_url; API key from an environment variable, never logged).
  A labelled grid overlay is sent with the task; the model reasons first, then answers JSON that is validated and
  retried with the reason on failure. The mask choice is a second query with numbered mask overlays in the same
  conversation. At run time (`locate`) the same grid query on the new view says where the task object is; the
  detector tries the scene clusters inside those cells first. The offline backend has no run-time query: without
  a demo there is nothing to ground it in, so detection searches every plausible cluster.
"""

from __future__ import annotations

import base64
import json
import os
import re
import string
from dataclasses import dataclass, field

import cv2
import numpy as np

from kalm_perception.geometry import RGBDFrame, in_image, world_to_pixels


class ProposalError(RuntimeError):
    """The backend could not produce a valid proposal; the message says why (every attempt)."""


@dataclass
class Demo:
    """One demonstration: the initial calibrated RGBD frame and the end-effector path in the world frame; the
    recording's last frame, from the same camera, when known (what the demo moved: `moving_pixels`)."""

    frame: RGBDFrame
    ee_positions: np.ndarray              # (T, 3)
    gripper_closed: np.ndarray | None = None  # (T,) in [0, 1] (1 = closed), None if unknown
    name: str = "demo"
    final_frame: RGBDFrame | None = None


@dataclass(frozen=True)
class Grid:
    rows: int = 6
    cols: int = 8

    def labels(self) -> list[str]:
        return [f"{string.ascii_uppercase[r]}{c + 1}" for r in range(self.rows) for c in range(self.cols)]

    def cell_of(self, shape: tuple[int, int], uv: np.ndarray) -> str:
        height, width = shape
        row = int(np.clip(uv[1] * self.rows // height, 0, self.rows - 1))
        col = int(np.clip(uv[0] * self.cols // width, 0, self.cols - 1))
        return f"{string.ascii_uppercase[row]}{col + 1}"

    def bounds(self, shape: tuple[int, int], label: str) -> tuple[int, int, int, int]:
        """(u0, v0, u1, v1) pixel box of a cell, end-exclusive."""
        row, col = self.parse(label)
        height, width = shape
        return (col * width // self.cols, row * height // self.rows, (col + 1) * width // self.cols,
                (row + 1) * height // self.rows)

    def parse(self, label: str) -> tuple[int, int]:
        match = re.fullmatch(r"([A-Za-z])(\d+)", label.strip())
        if not match:
            raise ValueError(f"'{label}' is not a grid cell label like 'B3'")
        row, col = string.ascii_uppercase.index(match.group(1).upper()), int(match.group(2)) - 1
        if not (0 <= row < self.rows and 0 <= col < self.cols):
            raise ValueError(f"cell '{label}' is outside the {self.rows}x{self.cols} grid")
        return row, col

    def region(self, shape: tuple[int, int], labels: list[str]) -> np.ndarray:
        mask = np.zeros(shape, dtype=bool)
        for label in labels:
            u0, v0, u1, v1 = self.bounds(shape, label)
            mask[v0:v1, u0:u1] = True
        return mask

    def ring(self, label: str, radius: int) -> list[str]:
        row, col = self.parse(label)
        rows = range(max(0, row - radius), min(self.rows, row + radius + 1))
        cols = range(max(0, col - radius), min(self.cols, col + radius + 1))
        return [f"{string.ascii_uppercase[r]}{c + 1}" for r in rows for c in cols]


def draw_grid(rgb: np.ndarray, grid: Grid) -> np.ndarray:
    """Grid overlay with a text label in every cell."""
    out = rgb.copy()
    shape = rgb.shape[:2]
    scale = max(0.3, min(shape) / 900)
    for label in grid.labels():
        u0, v0, u1, v1 = grid.bounds(shape, label)
        cv2.rectangle(out, (u0, v0), (u1 - 1, v1 - 1), (255, 255, 255), 1)
        cv2.putText(out, label, (u0 + 2, v0 + int(14 * scale * 2)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3)
        cv2.putText(out, label, (u0 + 2, v0 + int(14 * scale * 2)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 0), 1)
    return out


PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
                    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]], dtype=np.uint8)


def draw_masks(rgb: np.ndarray, masks: list[np.ndarray]) -> np.ndarray:
    """Numbered, coloured mask overlays (numbers start at 1, at each mask's interior-most pixel)."""
    out = rgb.astype(np.float32)
    for index, mask in enumerate(masks):
        out[mask] = 0.5 * out[mask] + 0.5 * PALETTE[index % len(PALETTE)]
    out = out.astype(np.uint8)
    for index, mask in enumerate(masks):
        distance = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
        v, u = np.unravel_index(int(distance.argmax()), mask.shape)
        cv2.putText(out, str(index + 1), (int(u) - 5, int(v) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3)
        cv2.putText(out, str(index + 1), (int(u) - 5, int(v) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
    return out


@dataclass
class CellProposal:
    cells: list[str]
    rationale: str
    contact_pixel: tuple[int, int] | None = None
    prompt_pixels: list[tuple[int, int]] = field(default_factory=list)  # more prompts (on the part that moved)


@dataclass
class MaskChoice:
    index: int
    rationale: str
    support: int | None = None  # a larger mask holding the chosen part and what it hangs on (candidates on both)
    part: np.ndarray | None = None  # (H, W) bool: the part within the chosen mask, which is then its support


@dataclass
class Contact:
    """Where the demo touches the scene, in the seeding frame."""

    index: int              # index into the path
    position: np.ndarray    # (3,) world: the touched surface point
    pixel: np.ndarray       # (2,) float (u, v) of that point
    cue: str                # "gripper closes" | "nearest approach"


def find_contacts(demo: Demo, count: int = 3, min_separation: float = 0.05, ignore_start: float = 0.1,
                  close_threshold: float = 0.5, grasp_distance: float = 0.05) -> list[Contact]:
    """Contact cues in order of preference: the first closing of the gripper within `grasp_distance` of the scene
    (fingers that close away from everything, as a pushing expert's do at the start, grasp nothing), then the
    nearest approaches to the scene.

    The scene is the first frame's cloud above the support plane (touching the table is no cue), without the
    points within `ignore_start` of the path's first position (the gripper itself). A contact's position and
    pixel are those of the scene point nearest to the end effector there: the surface that is touched.
    """
    from scipy.spatial import cKDTree

    from kalm_perception.registration.clouds import scene_cloud
    from kalm_perception.registration.config import RegistrationConfig
    from kalm_perception.registration.scene import remove_support_planes

    frame = demo.frame
    path = np.asarray(demo.ee_positions, dtype=float)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) == 0:
        raise ProposalError(f"{demo.name}: end-effector path must be (T, 3), got {path.shape}")
    visible = in_image(frame, world_to_pixels(frame, path))
    if not visible.any():
        raise ProposalError(f"{demo.name}: the end-effector path never projects into the first frame "
                            "(check the camera extrinsics)")
    config = RegistrationConfig()
    scene, _ = scene_cloud(frame, config)
    above, _ = remove_support_planes(scene, config)
    scene = scene[above]
    scene = scene[np.linalg.norm(scene - path[0], axis=1) > ignore_start]
    if len(scene) == 0:
        raise ProposalError(f"{demo.name}: nothing above the table in the first frame to ground the proposal in")
    distance, nearest = cKDTree(scene).query(path)
    distance[~visible] = np.inf

    world = frame.points_world()

    def contact(k: int, cue: str) -> Contact:
        surface = scene[nearest[k]]
        return Contact(k, surface, _snap_pixel(frame, world, surface), cue)

    contacts: list[Contact] = []
    if demo.gripper_closed is not None:
        closed = np.asarray(demo.gripper_closed) >= close_threshold
        closing = closed & ~np.r_[False, closed[:-1]]  # the steps where the fingers start to close
        grasps = np.nonzero(closing & (distance <= grasp_distance))[0]
        if len(grasps):
            contacts.append(contact(int(grasps[0]), "gripper closes"))
    for k in np.argsort(distance):
        if not np.isfinite(distance[k]) or len(contacts) >= count:
            break
        candidate = contact(int(k), "nearest approach")
        if all(np.linalg.norm(candidate.position - c.position) >= min_separation for c in contacts):
            contacts.append(candidate)
    if not contacts:
        raise ProposalError(f"{demo.name}: no contact cue (the gripper never closes in view and the path never "
                            "comes near the scene)")
    return contacts


def _snap_pixel(frame: RGBDFrame, world: np.ndarray, point: np.ndarray, window: int = 4) -> np.ndarray:
    """The pixel near `point`'s projection whose own 3-D point is nearest to it (not a silhouette neighbour)."""
    u, v = np.rint(world_to_pixels(frame, point[None])[0]).astype(int)
    height, width = frame.shape
    v0, v1, u0, u1 = max(0, v - window), min(height, v + window + 1), max(0, u - window), min(width, u + window + 1)
    distance = np.linalg.norm(world[v0:v1, u0:u1] - point, axis=2)
    if not np.isfinite(distance).any():
        return np.array([u, v], dtype=float)
    dv, du = np.unravel_index(int(np.nanargmin(distance)), distance.shape)
    return np.array([u0 + du, v0 + dv], dtype=float)


MIN_CANDIDATE_PIXELS = 60  # a mask must hold enough pixels for N_c spread-out candidates


def moving_pixels(demo: Demo, tolerance: float = 0.015, radius: float = 0.3, ignore_start: float = 0.1
                  ) -> np.ndarray | None:
    """(H, W) bool: the first frame's pixels whose surface the demo moved away, None without a last frame. A
    point above the table, within `radius` of the demo's contact, moved when the last frame (same camera) has no
    point within `tolerance` of it; the gripper's own start (`ignore_start` around the path's first position) and
    the moved pixels connected to it (the arm) are no motion. An arm that hides the object in the last frame
    reads as motion too: the mask choice that uses this (`OfflineProposer.choose_mask`) weighs overlap with the
    whole moved region, which such a band does not fill."""
    from scipy.spatial import cKDTree

    from kalm_perception.registration.clouds import scene_cloud
    from kalm_perception.registration.config import RegistrationConfig
    from kalm_perception.registration.scene import remove_support_planes

    last = demo.final_frame
    if last is None:
        return None
    if last.shape != demo.frame.shape:
        raise ProposalError(f"{demo.name}: the last frame is {last.shape[1]}x{last.shape[0]}, the first "
                            f"{demo.frame.shape[1]}x{demo.frame.shape[0]} (one camera must record both)")
    try:
        contact = find_contacts(demo, count=1)[0].position
    except ProposalError:
        return None
    config = RegistrationConfig()
    first = demo.frame.points_world()
    support = remove_support_planes(scene_cloud(demo.frame, config)[0], config)[1]
    above = demo.frame.valid if support is None else \
        demo.frame.valid & (np.nan_to_num(first[..., 2], nan=-np.inf) > support + config.support.plane_distance)
    gripper = above & (np.linalg.norm(first - np.asarray(demo.ee_positions[0]), axis=2) <= ignore_start)
    later = last.points_world()[last.valid]
    if not above.any() or len(later) == 0:
        return np.zeros(demo.frame.shape, dtype=bool)
    distance, _ = cKDTree(later).query(first[above], distance_upper_bound=tolerance)
    moved = np.zeros(demo.frame.shape, dtype=bool)
    moved[above] = ~np.isfinite(distance)
    moved &= ~gripper
    near = np.linalg.norm(np.nan_to_num(first, nan=np.inf) - contact, axis=2) <= radius
    return moved & near & ~_attached(moved, gripper)


def _attached(moved: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """The moved pixels connected (in the image) to the gripper's start: the arm, which moves too."""
    count, labels = cv2.connectedComponents((moved | gripper).astype(np.uint8), connectivity=8)
    arm = np.unique(labels[gripper])
    return np.isin(labels, arm[arm > 0]) & moved


class OfflineProposer:
    """Deterministic proposals from the seeding demo's contact cues (no model, no network)."""

    name = "offline"

    def __init__(self, grid: Grid | None = None, prompts_on_motion: int = 6, min_motion_overlap: float = 0.2,
                 max_part_share: float = 0.6) -> None:
        self.grid = grid or Grid()
        self.prompts_on_motion = prompts_on_motion
        self.min_motion_overlap = min_motion_overlap
        self.max_part_share = max_part_share  # moved pixels filling less of the chosen mask: they are the part
        self._contact: Contact | None = None
        self._moved: np.ndarray | None = None

    def propose_cells(self, demo: Demo, task: str, round_index: int, feedback: str = "") -> CellProposal:
        contacts = find_contacts(demo)
        # Round 0: the best cue's cell; round 1: its 3x3 ring; round 2+: the next cue's cell and ring.
        contact = contacts[min(round_index // 2, len(contacts) - 1)]
        self._contact = contact
        self._moved = moving_pixels(demo)
        cell = self.grid.cell_of(demo.frame.shape, contact.pixel)
        cells = [cell] if round_index % 2 == 0 else self.grid.ring(cell, 1)
        rationale = f"{contact.cue} at path step {contact.index}, pixel ({contact.pixel[0]:.0f}, " \
                    f"{contact.pixel[1]:.0f}) in cell {cell}"
        prompts: list[tuple[int, int]] = []
        if self._moved is not None and self._moved.sum() >= MIN_CANDIDATE_PIXELS:
            v, u = np.nonzero(self._moved)
            pick = np.linspace(0, len(u) - 1, self.prompts_on_motion).round().astype(int)
            prompts = [(int(u[k]), int(v[k])) for k in pick]
            rationale += f"; {int(self._moved.sum())} pixels near it moved by the end of the demo (prompted)"
        return CellProposal(cells, rationale, (int(round(contact.pixel[0])), int(round(contact.pixel[1]))),
                            prompts)

    def choose_mask(self, frame: RGBDFrame, masks: list[np.ndarray], task: str) -> MaskChoice:
        if not masks:
            raise ProposalError("no mask to choose from")
        if self._contact is None:
            return MaskChoice(0, "no contact cue known: first mask")
        moving = self._choose_moving(masks)
        if moving is not None:
            return moving
        u, v = np.clip(np.rint(self._contact.pixel).astype(int), 0, [frame.shape[1] - 1, frame.shape[0] - 1])
        window = (slice(max(0, v - 2), v + 3), slice(max(0, u - 2), u + 3))
        containing = [i for i, m in enumerate(masks) if m[window].any() and m.sum() >= MIN_CANDIDATE_PIXELS]
        points = frame.points_world()
        distances = []
        for mask in masks:
            inside = points[mask & frame.valid]
            distances.append(float(np.min(np.linalg.norm(inside - self._contact.position, axis=1)))
                             if len(inside) else np.inf)
        if containing:
            best = min(containing, key=lambda i: masks[i].sum())
            return MaskChoice(best, f"mask {best + 1} holds the contact pixel (smallest such mask with at least "
                                    f"{MIN_CANDIDATE_PIXELS} pixels)")
        best = int(np.argmin(distances))
        return MaskChoice(best, f"mask {best + 1} is nearest to the contact point ({distances[best] * 100:.1f} cm)")

    def _choose_moving(self, masks: list[np.ndarray]) -> MaskChoice | None:
        """The mask that best covers what moved during the demo (intersection over union with `moving_pixels`),
        and as its support the smallest larger mask holding most of it: the part and what it hangs on. Where the
        moved pixels fill under `max_part_share` of that mask, they are the part and the mask its support. None
        without motion or when no mask overlaps it by `min_motion_overlap`."""
        moved = self._moved
        if moved is None or moved.sum() < MIN_CANDIDATE_PIXELS:
            return None
        sizes = [int(m.sum()) for m in masks]
        overlap = [float((m & moved).sum()) / max(1, int((m | moved).sum())) if sizes[i] >= MIN_CANDIDATE_PIXELS
                   else 0.0 for i, m in enumerate(masks)]
        best = int(np.argmax(overlap))
        if overlap[best] < self.min_motion_overlap:
            return None
        part = masks[best]
        text = f"mask {best + 1} covers the part that moved during the demo (overlap {overlap[best]:.2f} with its " \
               f"{int(moved.sum())} moved pixels)"
        inside = part & moved
        if MIN_CANDIDATE_PIXELS <= inside.sum() <= self.max_part_share * sizes[best]:
            # The segmenter did not cut the part from what holds it (one colour): the moved pixels are the part.
            return MaskChoice(best, text + f"; its {int(inside.sum())} moved pixels are the part, the rest of it "
                                           "its support", best, inside)
        holders = [i for i, m in enumerate(masks)
                   if sizes[i] > 1.5 * sizes[best] and (m & part).sum() >= 0.8 * sizes[best]]
        support = min(holders, key=lambda i: sizes[i]) if holders else None
        text += "; no mask holds its support" if support is None else f"; mask {support + 1} holds it and its support"
        return MaskChoice(best, text, support)


def _image_content(rgb: np.ndarray) -> dict:
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ProposalError("could not encode the overlay image as PNG")
    return {"type": "image_url",
            "image_url": {"url": "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")}}


JSON_BLOCK = re.compile(r"```(?:json)?\s*(\{.*?\})\s*```", re.DOTALL)

CELL_PROMPT = """You see the first frame of a robot demonstration with a labelled grid drawn over it.
Task: "{task}".
First think step by step: describe the object the robot must act on and the part of it that matters for the task
(for example the handle of a drawer), and where that part is in the image.
Then, on the last lines, answer with a JSON block exactly like
```json
{{"object": "...", "part": "...", "cells": ["B3", "B4"]}}
```
using only cell labels drawn in the image (rows {rows}, columns 1-{cols}); list every cell the part
overlaps.{motion}{feedback}"""
MOTION_HINT = """
Between this first frame and the last frame of the demonstration, the surfaces in cells {cells} moved (the
robot's arm passing in front reads as motion too): the task's words decide which part matters."""

LOCATE_PROMPT = """You see the robot's camera view of a new scene with a labelled grid drawn over it.
Task: "{task}".
First think step by step: which object in this image is the one the task acts on, and where is it?
Then, on the last lines, answer with a JSON block exactly like
```json
{{"object": "...", "cells": ["B3", "B4"]}}
```
using only cell labels drawn in the image (rows {rows}, columns 1-{cols}); list every cell the object overlaps."""

MASK_PROMPT = """Here is the same image with {count} candidate masks, numbered 1 to {count}.
Think step by step about which mask covers the task-relevant part you described, then answer with a JSON block
```json
{{"mask": 1}}
```"""


@dataclass
class OpenAIProposer:
    """Proposals from a vision-language model behind an OpenAI-compatible chat-completions endpoint."""

    model: str
    base_url: str | None = None
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 60.0
    attempts: int = 3
    grid: Grid = field(default_factory=Grid)
    messages: list[dict] = field(default_factory=list)
    transcript: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"openai:{self.model}"

    def _client(self):
        from openai import OpenAI

        key = os.environ.get(self.api_key_env)
        if not key:
            raise ProposalError(f"openai backend: environment variable {self.api_key_env} is not set "
                                "(it must hold the API key; use a dummy value for a local server)")
        return OpenAI(api_key=key, base_url=self.base_url, timeout=self.timeout, max_retries=0)

    def _ask(self, content: list[dict], validate) -> tuple[object, str]:
        """Send one user turn; retry with the reason until `validate(text)` accepts the answer."""
        import openai

        client = self._client()
        self.messages.append({"role": "user", "content": content})
        failures = []
        for attempt in range(1, self.attempts + 1):
            try:
                response = client.chat.completions.create(model=self.model, messages=self.messages, temperature=0)
                text = response.choices[0].message.content or ""
            except openai.APITimeoutError:
                failures.append(f"attempt {attempt}: no answer within {self.timeout:.0f} s")
                continue
            except openai.APIStatusError as exc:
                failures.append(f"attempt {attempt}: HTTP {exc.status_code} from the endpoint")
                continue
            except openai.APIConnectionError as exc:
                failures.append(f"attempt {attempt}: cannot reach {self.base_url or 'the OpenAI API'} ({exc})")
                continue
            self.transcript.append(text)
            try:
                value = validate(text)
            except ValueError as exc:
                failures.append(f"attempt {attempt}: invalid answer ({exc})")
                self.messages.append({"role": "assistant", "content": text})
                retry = f"That answer was invalid: {exc}. Answer again, ending with the JSON block."
                self.messages.append({"role": "user", "content": [{"type": "text", "text": retry}]})
                continue
            self.messages.append({"role": "assistant", "content": text})
            return value, text
        raise ProposalError(f"{self.name}: no valid answer after {self.attempts} attempts: " + "; ".join(failures))

    @staticmethod
    def _json(text: str) -> dict:
        blocks = JSON_BLOCK.findall(text)
        candidates = blocks[-1:] if blocks else re.findall(r"\{[^{}]*\}", text)[-1:]
        if not candidates:
            raise ValueError("no JSON object found")
        try:
            value = json.loads(candidates[-1])
        except json.JSONDecodeError as exc:
            raise ValueError(f"JSON does not parse: {exc.msg}") from None
        if not isinstance(value, dict):
            raise ValueError("JSON answer is not an object")
        return value

    def _rows(self) -> str:
        return f"A-{string.ascii_uppercase[self.grid.rows - 1]}"

    def _cells(self, text: str) -> list[str]:
        cells = self._json(text).get("cells")
        if not isinstance(cells, list) or not cells or not all(isinstance(c, str) for c in cells):
            raise ValueError("'cells' must be a non-empty list of labels")
        for cell in cells:
            self.grid.parse(cell)
        return [c.strip().upper() for c in cells]

    def _ask_cells(self, frame: RGBDFrame, prompt: str) -> CellProposal:
        self.messages = []  # a fresh conversation (the mask query continues it)
        content = [{"type": "text", "text": prompt}, _image_content(draw_grid(frame.rgb, self.grid))]
        cells, text = self._ask(content, self._cells)
        return CellProposal(list(cells), text.strip())

    def propose_cells(self, demo: Demo, task: str, round_index: int, feedback: str = "") -> CellProposal:
        extra = f"\nA previous answer did not work: {feedback}. Choose differently." if feedback else ""
        moved = self.moved_cells(demo)
        motion = MOTION_HINT.format(cells=", ".join(moved)) if moved else ""
        return self._ask_cells(demo.frame, CELL_PROMPT.format(task=task, rows=self._rows(), cols=self.grid.cols,
                                                              motion=motion, feedback=extra))

    def moved_cells(self, demo: Demo, share: float = 0.1) -> list[str]:
        """The grid cells holding at least `share` of what moved during the demo (`moving_pixels`), a hint
        for the model; none without a last frame."""
        moved = moving_pixels(demo)
        if moved is None or moved.sum() < MIN_CANDIDATE_PIXELS:
            return []
        v, u = np.nonzero(moved)
        cells = [self.grid.cell_of(moved.shape, np.array([a, b])) for a, b in zip(u, v, strict=True)]
        counts = {c: cells.count(c) for c in dict.fromkeys(cells)}
        return [c for c in self.grid.labels() if counts.get(c, 0) >= share * len(cells)]

    def locate(self, frame: RGBDFrame, task: str) -> CellProposal:
        """Run time: the grid cells of `frame` that hold the task object."""
        return self._ask_cells(frame, LOCATE_PROMPT.format(task=task, rows=self._rows(), cols=self.grid.cols))

    def choose_mask(self, frame: RGBDFrame, masks: list[np.ndarray], task: str) -> MaskChoice:
        if not masks:
            raise ProposalError("no mask to choose from")

        def validate(text: str) -> int:
            number = self._json(text).get("mask")
            if not isinstance(number, int) or not 1 <= number <= len(masks):
                raise ValueError(f"'mask' must be a whole number from 1 to {len(masks)}, got {number!r}")
            return number - 1

        content = [{"type": "text", "text": MASK_PROMPT.format(count=len(masks))},
                   _image_content(draw_masks(frame.rgb, masks))]
        index, text = self._ask(content, validate)
        return MaskChoice(int(index), text.strip())


def make_locator(spec: str, base_url: str | None = None) -> OpenAIProposer | None:
    """The run-time query of a proposal backend: a VLM's `locate`, or None for `offline` (nothing to ground it)."""
    proposer = make_proposer(spec, base_url)
    return proposer if isinstance(proposer, OpenAIProposer) else None


def make_proposer(spec: str, base_url: str | None = None, grid: Grid | None = None):
    """`offline` (default) or `openai:<model>`."""
    grid = grid or Grid()
    if spec in ("", "offline"):
        return OfflineProposer(grid)
    if spec.startswith("openai:") and spec.split(":", 1)[1]:
        return OpenAIProposer(spec.split(":", 1)[1], base_url=base_url or os.environ.get("OPENAI_BASE_URL"),
                              grid=grid)
    raise ValueError(f"unknown proposal backend '{spec}' (expected 'offline' or 'openai:<model>')")
