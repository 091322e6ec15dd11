"""distill_skill: demos on disk -> skill directory. Shared by `kalm distill` and the /kalm/distill action, which
refuse to replace an existing skill's keypoints unless the request says `overwrite` (kalm_perception/skill.py)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kalm_perception.demos import DemoTopics, read_demos
from kalm_perception.distill import DistillationError, DistillConfig, Distiller, Progress, contact_cue, seed_order
from kalm_perception.features import FeatureCache, make_descriptor_backend
from kalm_perception.proposal import Demo, make_proposer
from kalm_perception.segmentation import make_segmenter
from kalm_perception.skill import refuse_existing_skill, write_report, write_skill


@dataclass
class DistillRequest:
    task: str
    demos: list[str]
    out_dir: Path
    vlm: str = "offline"
    segmenter: str = "offline"
    features: str = "xfeat"
    base_url: str | None = None
    topics: DemoTopics = field(default_factory=DemoTopics)
    camera_pose: np.ndarray | None = None
    max_rounds: int = 4
    overwrite: bool = False  # replace a skill already in out_dir (its files are kept as *.bak)


@dataclass
class DistillOutcome:
    success: bool
    message: str
    skill_dir: Path
    report_path: Path
    num_keypoints: int


def make_backends(request: DistillRequest) -> tuple:
    """(proposer, segmenter, descriptor backend) the request names."""
    return (make_proposer(request.vlm, request.base_url), make_segmenter(request.segmenter),
            make_descriptor_backend(request.features))


def distill_skill(request: DistillRequest, progress: Progress | None = None, cancelled=None) -> DistillOutcome:
    """Read the demos, run Algorithm 1 and write the skill (or, on failure, the report alone). A skill already in
    request.out_dir is an ExistingFileError unless request.overwrite."""
    progress = progress or (lambda stage, value, detail: None)
    if not request.task.strip():
        raise ValueError("the task description is empty")
    refuse_existing_skill(request.out_dir, request.overwrite)  # before the demos are read: that takes minutes
    backends = make_backends(request)  # first: a bad specification fails before any demo is read
    progress("load_demos", 0.0, f"reading {len(request.demos)} path(s)")
    demos = read_demos(request.demos, request.topics, request.camera_pose,
                       progress=lambda k, n: progress("load_demos", 0.05 * k / n, f"demo {k}/{n}"))
    return distill_demos(demos, request, progress, cancelled, backends)


def distill_demos(demos: list[Demo], request: DistillRequest, progress: Progress | None = None, cancelled=None,
                  backends: tuple | None = None) -> DistillOutcome:
    """Algorithm 1 on demos already in memory (request.demos is not read); writes the skill or the report."""
    progress = progress or (lambda stage, value, detail: None)
    proposer, segmenter, descriptor_backend = backends or make_backends(request)
    contacts = [contact_cue(d) for d in demos]
    seeds = seed_order(demos, contacts)
    progress("load_demos", 0.05, f"seed demo {demos[seeds[0]].name} (the object seen alone and whole, its "
                                 "contact nearest 45 deg above)")

    def scaled(stage: str, value: float, detail: str) -> None:
        progress(stage, 0.05 + 0.9 * value, detail)

    distiller = Distiller(proposer, segmenter, DistillConfig(max_rounds=request.max_rounds), progress=scaled,
                          cancelled=cancelled)
    name = request.out_dir.name
    try:
        result = distiller.run(demos, request.task, contacts, seeds)
    except DistillationError as exc:
        report = write_report(request.out_dir, exc.result, [d.frame for d in demos], proposer.grid)
        return DistillOutcome(False, str(exc), request.out_dir, report, 0)
    progress("write", 0.95, "describing keypoints and writing the skill")
    features = FeatureCache(descriptor_backend).get(demos[result.demo_order[0]].frame)
    descriptors = features.descriptors.sample(result.keypoint_pixels.astype(np.float32))
    voxels = features.geometry.pixel_voxel[result.keypoint_pixels[:, 1], result.keypoint_pixels[:, 0]]
    fpfh = features.geometry.fpfh[voxels]
    backends = {"vlm": proposer.name, "segmenter": segmenter.name, "features": descriptor_backend.name}
    parameters = {"distill": vars(distiller.config), "match": vars(distiller.match_config),
                  "registration": distiller.registration_config.settings()}
    out = write_skill(request.out_dir, name, result, [d.frame for d in demos], proposer.grid, descriptors, fpfh,
                      backends, parameters)
    progress("write", 1.0, f"wrote {out}")
    return DistillOutcome(True, result.message, out, out / "report.md", len(result.keypoints))
