"""Keypoint distillation, Algorithm 1 of the paper: propose, segment, sample, verify, re-propose.

Per round: the proposer picks grid cells of the seeding frame; query points sampled in them prompt the
segmenter; after NMS and confidence filtering the proposer picks one mask; farthest point sampling (Open3D) in
the mask gives N_c candidates; phi is run in every other demo; a candidate is kept if it is found in at least
(1 - delta) of the demos in which it is not occluded, and unoccluded in at least `min_visible` of them (the
paper counts every demo; with its camera range a point is often hidden by the object itself, see `found_rate`);
the round succeeds if kept / N_c >= gamma and at least `min_keypoints` are kept. "Found" in a demo means found
under the demo's registration (checked against its gripper contact) and put within `runtime_tolerance` of
there by the search run-time detection makes (no contact cue; `runtime_disagreements`).
Otherwise the proposer is asked again with the failure as feedback, up to `max_rounds`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kalm_perception.correspondence import Match
from kalm_perception.geometry import farthest_points, transform_points
from kalm_perception.matching import KeypointGroups, MatchConfig, RegistrationMatcher, make_groups
from kalm_perception.proposal import CellProposal, Demo, MaskChoice, ProposalError
from kalm_perception.reference import (
    FusedReference,
    carries_contact,
    contact_hypotheses,
    fuse_reference,
    near_contact,
    object_extent,
    object_points,
    on_support,
)
from kalm_perception.registration.clouds import scene_cloud
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.scene import remove_support_planes
from kalm_perception.registration.search import Registration
from kalm_perception.registration.symmetry import YawSymmetry, symmetric_poses
from kalm_perception.registration.yaw import angle_between, position_window, yaw_of, yaw_window
from kalm_perception.segmentation import ScoredMask, filter_masks

Progress = Callable[[str, float, str], None]  # (stage, overall progress in [0, 1], detail)
ROUND_STAGES = ("propose", "segment", "sample", "verify", "write")  # the stages a round reports, in order
# A round is given this share of the progress still ahead (the last round all of it): most distillations pass in
# their first round, whose bar then runs to 85% instead of stopping at 1/max_rounds and jumping to the end.
ROUND_SHARE = 0.85


def round_spans(max_rounds: int) -> list[tuple[float, float]]:
    """(base, span) of each round's share of the overall progress [0, 1]: each takes ROUND_SHARE of what is left,
    the last one the rest, so the bar never goes back and ends at 1 whichever round passes."""
    spans, base = [], 0.0
    for index in range(max_rounds):
        span = (1.0 - base) * (1.0 if index == max_rounds - 1 else ROUND_SHARE)
        spans.append((base, span))
        base += span
    return spans


def clock(seconds: float) -> str:
    """'m:ss' (or 'h:mm:ss')."""
    minutes, secs = divmod(int(round(max(0.0, seconds))), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}" if minutes >= 60 else f"{minutes}:{secs:02d}"


class DistillationError(RuntimeError):
    """Raised with the full failure report when no round passes verification."""

    def __init__(self, message: str, result: DistillResult) -> None:
        super().__init__(message)
        self.result = result


class Cancelled(RuntimeError):
    """Distillation stopped because the caller asked it to."""


def found_rate(found: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Per candidate, the fraction of the demos that can see it in which it was found. Under the paper's
    camera range a point on one face is hidden in many views (by the object itself); those demos cannot tell
    whether the candidate is consistent, so they do not count against it (`min_visible` bounds how few may)."""
    return found.sum(axis=0) / np.maximum(visible.sum(axis=0), 1)


def contact_cue(demo: Demo) -> np.ndarray | None:
    """Where the demo's gripper touched the object (proposal.find_contacts), or None when it shows no contact."""
    from kalm_perception.proposal import find_contacts

    try:
        return find_contacts(demo, count=1)[0].position
    except ProposalError:
        return None


def typical_extent(extents: list[float], whole: float) -> float:
    """The object's extent across the demos: the one that most of the others are within a factor `whole` of,
    the largest such when several are (0 without any). Not the median: an object cut apart (a button seen without
    its box) or merged (a box with the table's rim) in half the demos puts the median between the two, where no
    demo is."""
    support = [sum(whole * e <= other <= e / whole for other in extents) for e in extents]
    return max((n, e) for n, e in zip(support, extents, strict=True))[1] if extents else 0.0


def seed_order(demos: list[Demo], contacts: list[np.ndarray | None], elevation_deg: float = 45.0,
               config: RegistrationConfig | None = None, whole: float = 0.75) -> list[int]:
    """All demo indices, the best seed first. Preferred: a demo where the object is seen alone and whole
    (`reference.object_extent` within a factor `whole` of the demos' `typical_extent`: not one piece with the table's
    rim or the arm, whose reference the other demos do not register to, nor a handle seen apart from its
    drawer); among those, the one whose camera sees its contact cue from closest to `elevation_deg` above the
    horizontal (a view from 45 degrees shows the top and the sides an object on a table has). Demos without a
    contact cue rank by the pitch of their camera's optical axis instead. Ties keep the order."""
    config = config or RegistrationConfig()

    def distance_from_ideal(i: int) -> float:
        camera = demos[i].frame.camera_position
        target = contacts[i] if contacts[i] is not None else camera + demos[i].frame.T_world_cam[:3, 2]
        offset = camera - target
        elevation = np.degrees(np.arctan2(offset[2], np.linalg.norm(offset[:2])))
        return abs(elevation - elevation_deg)

    extents = [None if contacts[i] is None else object_extent(demos[i].frame, contacts[i], config)
               for i in range(len(demos))]
    typical = typical_extent([e for e in extents if e is not None], whole)
    alone_and_whole = [e is not None and whole * typical <= e <= typical / whole for e in extents]
    return sorted(range(len(demos)), key=lambda i: (not alone_and_whole[i], distance_from_ideal(i), i))


@dataclass(frozen=True)
class DistillConfig:
    num_candidates: int = 50      # N_c (reference code: 50)
    num_keypoints: int = 8        # keypoints written to the skill (chosen by FPS among the kept)
    min_keypoints: int = 8
    delta: float = 0.3
    gamma: float = 0.5
    min_visible: float = 0.5      # a candidate must be unoccluded in this fraction of the verifying demos
    max_rounds: int = 4
    prompts_per_cell: int = 4
    seed_demos: int = 3           # seed demos tried, round-robin, when `run` is given several
    seed: int = 0
    # Verify as run time will detect: in each demo, a candidate also counts as not found where the run-time search
    # (no contact cue; the demos' yaw and position windows) places it this far (m) from the contact-checked
    # registration (`runtime_disagreements`). 0 turns the check off.
    runtime_tolerance: float = 0.02
    part_share: float = 0.75  # of the candidates, on the moving part when the proposer names its support too
    # Outlier demos (`flag_outliers`): a demo is set aside when its registered pose or its share of candidates found
    # lies beyond median + outlier_k * MAD of the demos' (a robust spread) and beyond these absolute tolerances;
    # at most `max_outliers` of the verifying demos (the most deviant first).
    outlier_k: float = 3.0
    outlier_position: float = 0.20     # m, horizontal (Meta-World places an object within about 0.2 m)
    outlier_yaw_deg: float = 90.0      # the demos of the benchmarks turn the object by up to +-45 deg
    outlier_found_share: float = 0.5   # a demo finding this share fewer of the candidates it sees than the median
    max_outliers: float = 1 / 3


@dataclass
class RoundRecord:
    index: int
    seed: int = 0                                # the seed demo (index into the demos given to `run`)
    proposal: CellProposal | None = None
    masks: list[ScoredMask] = field(default_factory=list)
    choice: MaskChoice | None = None
    candidates: np.ndarray | None = None         # (N_c, 3) reference world
    candidate_pixels: np.ndarray | None = None   # (N_c, 2)
    found: np.ndarray | None = None              # (D - 1, N_c) bool
    visible: np.ndarray | None = None            # (D - 1, N_c) bool: not occluded (the demo can tell)
    reasons: list[list[str]] = field(default_factory=list)  # per demo, per candidate
    kept: np.ndarray | None = None               # (N_c,) bool
    registration_scores: list[float] = field(default_factory=list)  # per demo (seed = 1)
    masks_on_support: int = 0                    # masks dropped before the choice: they lie on the table
    outliers: dict[int, str] = field(default_factory=dict)  # verifying demo row -> why it was set aside
    outlier_names: dict[str, str] = field(default_factory=dict)  # the same by demo name, for the report
    failure: str = ""

    def consistent(self) -> np.ndarray:
        """(D - 1,) bool: the verifying demos that count (not set aside as outliers)."""
        rows = np.ones(len(self.found), dtype=bool)
        rows[list(self.outliers)] = False
        return rows


@dataclass
class DistillResult:
    task: str
    success: bool
    rounds: list[RoundRecord]
    keypoints: np.ndarray | None = None         # (K, 3) reference world
    keypoint_pixels: np.ndarray | None = None   # (K, 2)
    groups: KeypointGroups | None = None
    reference: FusedReference | None = None
    matches: list[list[Match]] = field(default_factory=list)  # per demo (seed first), per keypoint
    timings: dict[str, float] = field(default_factory=dict)
    message: str = ""
    demo_yaws_deg: list[float] = field(default_factory=list)  # the object's turn from the seed in each matched demo
    demo_positions: list[list[float]] = field(default_factory=list)  # the reference's centre in each matched demo
    yaw_symmetry: str = "none"  # the reference's (`registration.symmetry.YawSymmetry.label`)
    demo_order: list[int] = field(default_factory=list)  # the rows of `matches`: indices into run's demos, seed first
    outlier_demos: dict[str, str] = field(default_factory=dict)  # demo name -> why it was set aside


def sample_prompts(demo: Demo, proposal: CellProposal, grid, per_cell: int, rng: np.random.Generator) -> np.ndarray:
    """Query points uniformly in each chosen cell (valid depth only), plus the contact pixel when known and the
    proposal's own prompts (on the part that moved)."""
    frame = demo.frame
    prompts = ([] if proposal.contact_pixel is None else [proposal.contact_pixel]) + list(proposal.prompt_pixels)
    for label in proposal.cells:
        u0, v0, u1, v1 = grid.bounds(frame.shape, label)
        v, u = np.nonzero(frame.valid[v0:v1, u0:u1])
        if len(u):
            pick = rng.choice(len(u), size=min(per_cell, len(u)), replace=False)
            prompts += [(int(u[k] + u0), int(v[k] + v0)) for k in pick]
    return np.array(prompts, dtype=int).reshape(-1, 2)


@dataclass
class _Round:
    """One round's inputs (demos[0] is the seed) and its share of the overall progress, [base, base + span]."""

    demos: list[Demo]
    contacts: list[np.ndarray | None]
    task: str
    record: RoundRecord
    rng: np.random.Generator
    base: float
    span: float

    @property
    def seed(self) -> Demo:
        return self.demos[0]

    def at(self, fraction: float) -> float:
        """The overall progress `fraction` of the way through this round."""
        return self.base + fraction * self.span


class Distiller:
    def __init__(self, proposer, segmenter, config: DistillConfig | None = None,
                 match_config: MatchConfig | None = None, registration_config: RegistrationConfig | None = None,
                 progress: Progress | None = None, cancelled: Callable[[], bool] | None = None) -> None:
        self.proposer = proposer
        self.segmenter = segmenter
        self.config = config or DistillConfig()
        self.match_config = match_config or MatchConfig()
        self.registration_config = registration_config or RegistrationConfig()
        self._progress = progress or (lambda stage, value, detail: None)
        self._cancelled = cancelled or (lambda: False)
        self.timings: dict[str, float] = {}
        self._current: _Round | None = None  # the round running, for its progress line
        self._round_started = 0.0
        self._round_seconds: list[float] = []  # of the rounds that ran to verification

    def _stage(self, stage: str, value: float, detail: str) -> None:
        if self._cancelled():
            raise Cancelled(f"cancelled during {stage}")
        self._progress(stage, value, f"{detail} [{self._where(stage, value)}]" if self._current else detail)

    def _where(self, stage: str, value: float) -> str:
        """'round 1 of up to 4, stage 4/5 verify, 0:42 in the round, about 0:30 left if it passes': the estimate
        from the rounds that ended (a round's time varies little), else from this round's own pace."""
        this = self._current
        elapsed = time.monotonic() - self._round_started
        fraction = min(1.0, max(0.0, (value - this.base) / this.span)) if this.span > 0 else 1.0
        step = f"stage {ROUND_STAGES.index(stage) + 1}/{len(ROUND_STAGES)} {stage}" if stage in ROUND_STAGES \
            else stage
        text = f"round {this.record.index + 1} of up to {self.config.max_rounds}, {step}, {clock(elapsed)} in the round"
        if self._round_seconds:
            left = max(0.0, float(np.mean(self._round_seconds)) - elapsed)
        elif fraction >= 0.1:
            left = elapsed * (1.0 - fraction) / fraction
        else:
            return text + ", estimating the time left"
        return text + f", about {clock(left)} left if it passes"

    def _timed(self, stage: str, function, *args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - start

    def run(self, demos: list[Demo], task: str, contacts: list[np.ndarray | None] | None = None,
            seeds: list[int] | None = None) -> DistillResult:
        """Algorithm 1; `contacts`: each demo's contact_cue, when already known. `seeds`: demo indices to seed
        from, best first (default: demos[0]); rounds go round-robin over the first `config.seed_demos` of them,
        each seed's proposer asked for its next proposal on its next turn (a seed whose reference the other demos
        do not register to fails whatever cells are proposed on it)."""
        if len(demos) < 2:
            raise ValueError(f"distillation needs at least 2 demos (one to seed, one to verify), got {len(demos)}")
        contacts = [contact_cue(d) for d in demos] if contacts is None else contacts
        seeds = (list(seeds) if seeds else [0])[: max(1, self.config.seed_demos)]
        rng = np.random.default_rng(self.config.seed)
        rounds: list[RoundRecord] = []
        feedback = ""
        spans = round_spans(self.config.max_rounds)
        for index in range(self.config.max_rounds):
            seed = seeds[index % len(seeds)]
            order = [seed] + [i for i in range(len(demos)) if i != seed]
            record = RoundRecord(index, seed)
            rounds.append(record)
            result = self._round([demos[i] for i in order], [contacts[i] for i in order], task, record, feedback,
                                 rng, spans[index], index // len(seeds))
            if result is not None:
                result.rounds, result.demo_order = rounds, order
                result.timings = dict(self.timings)
                return result
            feedback = record.failure
        summary = "; ".join(f"round {r.index + 1} (seed {demos[r.seed].name}): {r.failure}" for r in rounds)
        result = DistillResult(task, False, rounds, timings=dict(self.timings),
                               message=f"no keypoint set passed verification in {len(rounds)} rounds: {summary}")
        raise DistillationError(result.message, result)

    def _round(self, demos: list[Demo], contacts: list[np.ndarray | None], task: str, record: RoundRecord,
               feedback: str, rng: np.random.Generator, share: tuple[float, float],
               proposal_round: int) -> DistillResult | None:
        """One round with demos[0] as the seed (`proposal_round`: how many rounds this seed had before; `share`:
        its (base, span) of the overall progress); None when a stage fails (`record.failure` says why)."""
        self._current, self._round_started = _Round(demos, contacts, task, record, rng, *share), time.monotonic()
        try:
            return self._round_stages(self._current, feedback, proposal_round)
        finally:
            if record.kept is not None:  # it ran to verification: a round's time (one ended earlier is no guide)
                self._round_seconds.append(time.monotonic() - self._round_started)
            self._current = None

    def _round_stages(self, this: _Round, feedback: str, proposal_round: int) -> DistillResult | None:
        record = this.record
        if not self._propose_cells(this, feedback, proposal_round):
            return None
        segmented = self._segment(this)
        if segmented is None:
            return None
        chosen = self._choose_mask(this)
        if chosen is None:
            return None
        mask, support = chosen
        self._sample_candidates(this, mask, support)
        reference, matcher = self._fuse_reference(this, mask if support is None else mask | support, *segmented)
        groups, registrations = self._verify(this, reference, matcher)
        if not self._enough_verified(record):
            return None
        return self._result(this, reference, matcher, groups, registrations)

    def _propose_cells(self, this: _Round, feedback: str, proposal_round: int) -> bool:
        """The proposer's grid cells on the seed (`record.proposal`)."""
        self._stage("propose", this.at(0.0), f"round {this.record.index + 1} (seed {this.seed.name}): asking "
                                             f"{self.proposer.name} for cells")
        try:
            this.record.proposal = self._timed("propose", self.proposer.propose_cells, this.seed, this.task,
                                               proposal_round, feedback)
        except ProposalError as exc:
            this.record.failure = f"proposal failed: {exc}"
            return False
        return True

    def _segment(self, this: _Round) -> tuple[tuple[np.ndarray, np.ndarray], float | None] | None:
        """Masks prompted in the proposed cells, filtered, without those on the table (`record.masks`); returns
        the seed's scene cloud and the table's height, which the object's cut reuses."""
        record, frame = this.record, this.seed.frame
        self._stage("segment", this.at(0.1), f"cells {', '.join(record.proposal.cells)}")
        prompts = sample_prompts(this.seed, record.proposal, self.proposer.grid, self.config.prompts_per_cell,
                                 this.rng)
        if len(prompts) == 0:
            record.failure = f"no valid-depth pixel in cells {record.proposal.cells}"
            return None
        raw = self._timed("segment", self.segmenter.segment, frame, prompts)
        masks = filter_masks(raw)
        scene = scene_cloud(frame, self.registration_config)
        support = remove_support_planes(scene[0], self.registration_config)[1]
        flat = on_support(frame, [m.mask for m in masks], support, self.registration_config)
        record.masks, record.masks_on_support = [m for m, f in zip(masks, flat, strict=True) if not f], sum(flat)
        if not record.masks:
            record.failure = (f"no mask passed filtering ({len(raw)} raw masks from {len(prompts)} prompts, "
                              f"{record.masks_on_support} of those left lie on the table)")
            return None
        return scene, support

    def _choose_mask(self, this: _Round) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The proposer's mask (`record.choice`), or the part it marks in it, and its support's mask if it names
        one, valid-depth pixels only."""
        record, frame = this.record, this.seed.frame
        try:
            record.choice = self._timed("propose", self.proposer.choose_mask, frame, [m.mask for m in record.masks],
                                        this.task)
        except ProposalError as exc:
            record.failure = f"mask choice failed: {exc}"
            return None
        support, part = getattr(record.choice, "support", None), getattr(record.choice, "part", None)
        chosen = record.masks[record.choice.index].mask if part is None else part
        return chosen & frame.valid, None if support is None else record.masks[support].mask & frame.valid

    def _sample_candidates(self, this: _Round, mask: np.ndarray, support: np.ndarray | None = None) -> None:
        """N_c candidates by farthest point sampling (`record.candidates`, `record.candidate_pixels`): in the mask,
        or with a support mask `config.part_share` of them on the part and the rest on its support."""
        record, n = this.record, self.config.num_candidates
        self._stage("sample", this.at(0.2), f"mask {record.choice.index + 1}: {int(mask.sum())} pixels")
        world_image = this.seed.frame.points_world()
        on_part = n if support is None else int(round(self.config.part_share * n))
        regions = [(mask, n)] if support is None else [(mask, on_part), (support & ~mask, n - on_part)]
        candidates, pixels = [], []
        for region, count in regions:
            v, u = np.nonzero(region)
            world = world_image[v, u]
            chosen = self._timed("sample", farthest_points, world, count) if len(world) else np.zeros(0, dtype=int)
            candidates.append(world[chosen])
            pixels.append(np.stack([u[chosen], v[chosen]], axis=1))
        record.candidates, record.candidate_pixels = np.concatenate(candidates), np.concatenate(pixels)

    def _fuse_reference(self, this: _Round, mask: np.ndarray, scene: tuple[np.ndarray, np.ndarray],
                        support: float | None) -> tuple[FusedReference, RegistrationMatcher]:
        """The object holding the mask, fused with the other demos' views, and a matcher for it."""
        obj_points, obj_colors, support = self._timed("reference", object_points, this.seed.frame, mask,
                                                      self.registration_config, support_height=support, scene=scene)
        demos = this.demos

        def fused(i: int) -> None:
            self._stage("verify", this.at(0.25 + 0.35 * i / len(demos)), f"fusing demo {i + 1}/{len(demos)}")

        reference = self._timed("reference", fuse_reference, [d.frame for d in demos], obj_points, obj_colors,
                                self.registration_config, this.contacts, progress=fused, support_height=support)
        return reference, RegistrationMatcher(reference.cloud, self.match_config, self.registration_config, support)

    def _verify(self, this: _Round, reference: FusedReference, matcher: RegistrationMatcher
                ) -> tuple[KeypointGroups, list[tuple[Registration | None, float | None]]]:
        """phi for every candidate in every other demo (`record.found`, `record.visible`, `record.reasons`,
        `record.registration_scores`), then the run-time search's disagreements; returns the candidates' groups
        and each verifying demo's registration with its score threshold."""
        record, demos = this.record, this.demos
        groups = make_groups(record.candidates, reference.cloud, self.match_config, this.rng)
        found, occluded, reasons, registrations = [], [], [], []
        record.registration_scores = [1.0]
        for i, demo in enumerate(demos[1:], start=1):
            self._stage("verify", this.at(0.6 + 0.35 * i / len(demos)),
                        f"matching {len(groups.positions)} candidates in {demo.name}")
            registration, min_score = self._timed("verify", self._register_demo, matcher, reference, demo, i,
                                                  this.contacts)
            matches = self._timed("verify", matcher.match, groups, demo.frame, "verify", registration, min_score)
            record.registration_scores.append(0.0 if registration is None else float(registration.score))
            found.append([m.found for m in matches])
            occluded.append([m.occluded for m in matches])
            reasons.append([m.reason for m in matches])
            registrations.append((registration, min_score))
        record.outliers = flag_outliers(reference, registrations, np.array(found, dtype=bool),
                                        ~np.array(occluded, dtype=bool), self.config)
        record.outlier_names = {demos[j + 1].name: why for j, why in record.outliers.items()}
        # The outliers give no run-time window and are not searched: the windows come from the consistent demos.
        consistent = [(None, m) if j in record.outliers else (r, m) for j, (r, m) in enumerate(registrations)]
        if self.config.runtime_tolerance > 0:
            self._stage("verify", this.at(0.95), "searching every demo as run-time detection will")
            self._timed("verify", runtime_disagreements, matcher, reference, demos, consistent, record.candidates,
                        self.config.runtime_tolerance, found, reasons)
        record.found, record.reasons = np.array(found, dtype=bool), reasons
        record.visible = ~np.array(occluded, dtype=bool)
        return groups, consistent

    def _enough_verified(self, record: RoundRecord) -> bool:
        """Whether enough candidates passed (`record.kept`): found in at least 1 - delta of the demos that can see
        them and visible in at least `min_visible`; at least gamma of them and `min_keypoints`."""
        rows = record.consistent()
        rate = found_rate(record.found[rows], record.visible[rows])
        record.kept = (rate >= 1.0 - self.config.delta) & \
            (record.visible[rows].mean(axis=0) >= self.config.min_visible)
        kept = int(record.kept.sum())
        if kept / len(rate) < self.config.gamma or kept < self.config.min_keypoints:
            common = _most_common([r for per_demo in record.reasons for r in per_demo if r])
            record.failure = (f"{kept}/{len(rate)} candidates verified (need >= {self.config.gamma:.0%} and >= "
                              f"{self.config.min_keypoints}); most common rejection: {common}")
            return False
        return True

    def _result(self, this: _Round, reference: FusedReference, matcher: RegistrationMatcher, groups: KeypointGroups,
                registrations: list[tuple[Registration | None, float | None]]) -> DistillResult:
        """The round's keypoints (farthest points among the kept candidates) and each demo's matches of them."""
        record, demos = this.record, this.demos
        kept, total = int(record.kept.sum()), len(record.kept)
        self._stage("write", this.at(1.0), f"{kept} candidates verified")
        kept_index = np.nonzero(record.kept)[0]
        pick = kept_index[farthest_points(record.candidates[kept_index], self.config.num_keypoints)]
        keypoint_groups = KeypointGroups(groups.positions[pick], groups.colors[pick], groups.neighbours[pick],
                                         groups.neighbour_colors[pick])
        seed_matches = [Match(p.copy(), (int(px[0]), int(px[1])), 1.0)
                        for p, px in zip(record.candidates[pick], record.candidate_pixels[pick], strict=True)]
        # Each demo's keypoints as run-time detection places them (an occluded one keeps its registered position),
        # from the registrations verification made: the policy trains on what it will be given.
        matches = [seed_matches] + [
            [Match(None, None, 0.0, f"outlier demo: {record.outliers[j]}")] * len(pick) if j in record.outliers
            else matcher.match(keypoint_groups, demo.frame, "detect", registration, m)
            for j, (demo, (registration, m)) in enumerate(zip(demos[1:], registrations, strict=True))]
        placed = [r for (r, _), per_demo in zip(registrations, matches[1:], strict=True)
                  if r is not None and any(m.found for m in per_demo)]
        yaws, positions = demo_poses(reference, placed)
        return DistillResult(this.task, True, [], record.candidates[pick], record.candidate_pixels[pick],
                             keypoint_groups, reference, matches,
                             message=f"{len(pick)} keypoints from {kept}/{total} verified candidates in round "
                                     f"{record.index + 1}", demo_yaws_deg=yaws, demo_positions=positions,
                             yaw_symmetry="none" if matcher.symmetry is None else matcher.symmetry.label,
                             outlier_demos=dict(record.outlier_names))

    @staticmethod
    def _register_demo(matcher: RegistrationMatcher, reference: FusedReference, demo: Demo, i: int,
                       contacts: list[np.ndarray | None]) -> tuple[Registration | None, float | None]:
        """Demo i against the final reference, and the score threshold it is held to: refine the fusion's
        transform, or search again where fusion failed; with contact cues only registrations that carry the
        seed's contact onto demo i's count. When that finds nothing, any registration near demo i's contact, if
        it scores at least the registration threshold; else a full search. With contact cues no score threshold:
        the keypoint-level group check decides (as it did when this fallback ran inside `match`)."""
        known = reference.transforms[i]
        extra = [] if known is None else [known]
        has_contacts = contacts[0] is not None and contacts[i] is not None
        admissible, near = None, None
        if has_contacts:
            config = matcher.registration_config
            extra += contact_hypotheses(contacts[0], contacts[i])
            admissible = carries_contact(contacts[0], contacts[i], config.windows.contact_tolerance)
            near = near_contact(contacts[i], matcher.reference, config)
        registration = matcher.register(demo.frame, extra or None, search=known is None, admissible=admissible,
                                        near=near)
        threshold = 0.0 if has_contacts else None
        if registration is None and near is not None:
            registration = matcher.register(demo.frame, near=near)
            if registration is not None and registration.score < matcher.config.min_registration_score:
                registration = None  # a contact cue off the object (the gripper passed something else nearer)
        if registration is None and (has_contacts or known is not None):
            registration = matcher.register(demo.frame)
        return registration, threshold


def demo_poses(reference: FusedReference, placed: list[Registration]) -> tuple[list[float], list[list[float]]]:
    """The object's yaw (deg, from the seed) and reference centre in the seed and in each registered demo: what
    a skill records for run-time detection's yaw and position windows."""
    yaws = [0.0] + [round(float(np.degrees(yaw_of(r.transform[:3, :3]))), 1) for r in placed]
    centre = reference.cloud.points.mean(axis=0)
    positions = [[round(float(x), 4) for x in transform_points(T, centre[None])[0]]
                 for T in [np.eye(4)] + [r.transform for r in placed]]
    return yaws, positions


def robust_limit(values: np.ndarray, k: float, tolerance: float) -> float:
    """median + k * MAD (scaled to a normal's sigma) of `values`, and at least `tolerance`."""
    median = float(np.median(values))
    return max(tolerance, median + k * 1.4826 * float(np.median(np.abs(values - median))))


def flag_outliers(reference: FusedReference, registrations: list[tuple[Registration | None, float | None]],
                  found: np.ndarray, visible: np.ndarray, config: DistillConfig) -> dict[int, str]:
    """The verifying demos (rows of `registrations`, `found`, `visible`) that disagree with the others, with why:
    the object registered far from where the seed and the other demos put it (horizontal distance from their
    median position, or yaw from their medoid), or far fewer of the candidates found than in the others. A
    robust limit (`robust_limit`), so that one wrong demo cannot widen it; the seed is the reference and is never
    flagged. At most `config.max_outliers` of the demos, the most deviant (deviation / limit) first."""
    placed = [j for j, (r, _) in enumerate(registrations) if r is not None]
    candidates: dict[int, tuple[float, str]] = {}
    if len(placed) >= 3:
        yaws, positions = demo_poses(reference, [registrations[j][0] for j in placed])
        xy = np.asarray(positions)[:, :2]
        distance = np.linalg.norm(xy - np.median(xy, axis=0), axis=1)
        limit = robust_limit(distance, config.outlier_k, config.outlier_position)
        radians = np.radians(yaws)
        medoid = radians[int(np.argmin([np.median(angle_between(radians, y)) for y in radians]))]
        turn = np.degrees(angle_between(radians, medoid))
        turn_limit = robust_limit(turn, config.outlier_k, config.outlier_yaw_deg)
        for row, j in enumerate(placed, start=1):  # row 0 is the seed
            if distance[row] > limit:
                candidates[j] = (distance[row] / limit, f"registered {100 * distance[row]:.0f} cm from the demos' "
                                                         f"median position (limit {100 * limit:.0f} cm)")
            elif turn[row] > turn_limit:
                candidates[j] = (turn[row] / turn_limit, f"registered {turn[row]:.0f} deg turned from the demos' "
                                                         f"typical yaw (limit {turn_limit:.0f} deg)")
    share = found.sum(axis=1) / np.maximum(visible.sum(axis=1), 1)
    shortfall = float(np.median(share)) - share
    limit = robust_limit(shortfall, config.outlier_k, config.outlier_found_share)
    for j in np.flatnonzero(shortfall > limit):
        if int(j) not in candidates:
            candidates[int(j)] = (shortfall[j] / limit, f"found {share[j]:.0%} of the candidates it sees, the demos' "
                                                        f"median {np.median(share):.0%}")
    worst = sorted(candidates, key=lambda j: -candidates[j][0])[: int(config.max_outliers * len(registrations))]
    return {j: candidates[j][1] for j in sorted(worst)}


def runtime_disagreements(matcher: RegistrationMatcher, reference: FusedReference, demos: list[Demo],
                          registrations: list[tuple[Registration | None, float | None]], candidates: np.ndarray,
                          tolerance: float, found: list[list[bool]], reasons: list[list[str]]) -> None:
    """Marks, in `found` and `reasons` (per verifying demo, per candidate), the candidates that run-time
    detection would place elsewhere: each demo is searched again as `KeypointDetector` searches a new view (no
    contact cue, within the yaw and position windows the demos give) and a candidate found under the demo's
    contact-checked registration counts as not found where the two put it more than `tolerance` apart, or where
    the search finds nothing. Verification then measures what the keypoints are for: being found again without a
    demonstration: a reference the contact cues register in every demo but the search flips in new views would
    pass otherwise. A yaw-symmetric reference's turns are equally right: the search's pose is compared at the turn
    nearest the registration's."""
    placed = [r for r, _ in registrations if r is not None]
    if len(placed) < 2:
        return
    yaws, positions = demo_poses(reference, placed)
    windows = matcher.registration_config.windows
    admissible, near = yaw_window(yaws, windows.yaw_margin_deg), position_window(positions, windows.position_margin)
    for j, (demo, (registration, _)) in enumerate(zip(demos[1:], registrations, strict=True)):
        if registration is None or not any(found[j]):
            continue
        searched = matcher.search(demo.frame, admissible, near)
        apart = np.full(len(candidates), np.inf) if searched is None else \
            pose_disagreement(searched.transform, registration.transform, candidates, matcher.symmetry)
        for k in np.flatnonzero(np.array(found[j]) & (apart > tolerance)):
            found[j][k] = False
            reasons[j][k] = ("the run-time search does not find the object" if searched is None else
                             f"the run-time search places it {100 * apart[k]:.1f} cm away")


def pose_disagreement(searched: np.ndarray, registered: np.ndarray, points: np.ndarray,
                      symmetry: YawSymmetry | None) -> np.ndarray:
    """Per point, how far apart the two poses put it; with a symmetry, at the search's symmetric pose whose
    median distance is least."""
    placed = transform_points(registered, points)
    options = [searched] if symmetry is None else symmetric_poses(searched, symmetry)
    distances = [np.linalg.norm(transform_points(T, points) - placed, axis=1) for T in options]
    return min(distances, key=lambda d: float(np.median(d)))


def _most_common(reasons: list[str]) -> str:
    if not reasons:
        return "none"
    import re
    from collections import Counter

    # Percentages differ per keypoint; group by the wording only.
    counter = Counter(re.sub(r"\d+(\.\d+)?%?", "#", r) for r in reasons)
    wording, count = counter.most_common(1)[0]
    return f"'{wording}' ({count} of {len(reasons)})"
