"""The search itself: the reference registered into a frame over the scene's plausible clusters.

`register` (the entry point) runs `register_with` with colours matched in RGB, then, where that does not reach
`accept_score`, in RGB or hue. For each cluster `register_to_cluster` ranks the caller's and the grid's
hypotheses (FPFH RANSAC's where those do not reach `accept_score`) and refines the best with ICP; the winner's
quarter turns (those the yaw window can admit) are always compared (`flip_alternatives`); the best few are ranked
again at full resolution, and the winner gets the final point-to-plane, then plane-to-plane (generalized), ICP.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from kalm_perception.features import compute_fpfh
from kalm_perception.geometry import RGBDFrame, estimate_normals, rotation_about_z, transform_points
from kalm_perception.registration.clouds import ObjectCloud, SceneCrop, coarsened, scene_cloud
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.hypotheses import coarse_voxel, grid_hypotheses, local_search, ransac_hypotheses
from kalm_perception.registration.icp import icp_refine
from kalm_perception.registration.scene import in_region_first, plausible_clusters, remove_support_planes
from kalm_perception.registration.scoring import SceneScorer, Scored, better
from kalm_perception.registration.symmetry import YawSymmetry, canonical
from kalm_perception.registration.yaw import YawWindow, angle_between, yaw_of, yaw_placements
from kalm_runtime.compute import parallel_map

# a `Scored` hypothesis with the number of its cluster in the search's order
Placed = tuple[float, float, float, np.ndarray, int]


@dataclass
class Registration:
    transform: np.ndarray           # 4x4: reference -> scene
    score: float
    coverage: float
    free_space_violation: float
    cluster: int                    # index of the scene cluster
    alternatives: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (score, transform), worse ones


@dataclass(frozen=True)
class SearchConstraints:
    """What the caller knows of where and how the object lies in this frame (every field optional).

    extra: the caller's hypotheses (reference -> scene), tried on every cluster; search=False tries only those
    (a refinement of a known registration, e.g. after the reference grew). support_height: the table's height
    when known (skips the plane search; no vertical offset). admissible: only transforms it accepts count (e.g.
    those that carry the seed's gripper contact onto this demo's), so a flip that scores higher cannot end the
    search. region: an (H, W) image mask where the task object should be (a VLM's answer at run time): clusters
    seen inside it are tried first, most inside first. symmetry: the reference's (`yaw_symmetry`); the answer is
    turned within it to the yaw nearest the yaw window's centre (a YawWindow `admissible`) or else to no turn
    (the seed's own yaw). near: (point, radius): only clusters with a point within radius of point (on the table
    plane) are tried: where the object must be (a demo's gripper contact; at run time, where the demos had it),
    so a look-alike elsewhere (the arm's red links for a red button) is never tried.
    """

    extra: list[np.ndarray] | None = None
    search: bool = True
    support_height: float | None = None
    admissible: Callable[[np.ndarray], bool] | None = None
    region: np.ndarray | None = None
    symmetry: YawSymmetry | None = None
    near: tuple[np.ndarray, float] | None = None

    @property
    def support_known(self) -> bool:
        return self.support_height is not None

    @property
    def window(self) -> YawWindow | None:
        """The yaw window, when `admissible` is one."""
        return self.admissible if isinstance(self.admissible, YawWindow) else None


def register(source: ObjectCloud, frame: RGBDFrame, config: RegistrationConfig | None = None,
             constraints: SearchConstraints | None = None, seed: int = 0, crop: SceneCrop | None = None
             ) -> Registration | None:
    """Best registration of the reference object into `frame` (`register_with`), colours matched in RGB; only
    when that scores under `accept_score` (or finds nothing), matched in RGB or hue as well (`colours_agree`).
    Hue first would blur faces that one colour in several shades tells apart (the cell's drawer); RGB alone misses
    the faces a headlight lights. crop: only that part of the view is searched (`scene_crop`)."""
    config = config or RegistrationConfig()
    constraints = constraints or SearchConstraints()
    scene = scene_cloud(frame, config, crop)  # one scene cloud for both colour passes
    rgb_only = replace(config, scoring=replace(config.scoring, hue_tolerance_deg=0.0))
    plain = register_with(source, frame, rgb_only, constraints, seed, scene)
    if config.scoring.hue_tolerance_deg <= 0:
        return plain
    return retried(plain, lambda: register_with(source, frame, config, constraints, seed, scene),
                   config.acceptance.accept_score)


def retried(first: Registration | None, again: Callable[[], Registration | None], accept_score: float
            ) -> Registration | None:
    """`first` when it scored at least `accept_score`; else the better of it and `again()` (the same search under
    other settings)."""
    if first is not None and first.score >= accept_score:
        return first
    second = again()
    return second if second is not None and (first is None or second.score > first.score) else first


def register_with(source: ObjectCloud, frame: RGBDFrame, config: RegistrationConfig,
                  constraints: SearchConstraints | None = None, seed: int = 0,
                  scene: tuple[np.ndarray, np.ndarray] | None = None) -> Registration | None:
    """Best registration of the reference object into `frame` over all plausible clusters, or None.

    Clusters are tried largest first; one registered with `accept_score` ends the search. Hypotheses are ranked
    on 1 cm clouds; the best few are ranked again, and the best gets a final ICP and score, at the reference's full
    resolution. seed: RANSAC's random generator's seed. scene: the frame's `scene_cloud` (points, colours), when
    the caller has it (else made here from the whole view).
    """
    constraints = constraints or SearchConstraints()
    admissible = constraints.admissible or (lambda _T: True)
    rng = np.random.default_rng(seed)
    points, colors = scene if scene is not None else scene_cloud(frame, config)
    keep, _ = remove_support_planes(points, config, constraints.support_height)
    scorer = SceneScorer(frame, config)
    results, targets = search_clusters(source, frame, (points, colors, keep), scorer, config, constraints,
                                       admissible, rng)
    if constraints.search and results:
        best = max(results, key=lambda item: item[0])
        results += [(*r, best[4]) for r in flip_alternatives(source, targets[best[4]], best[3], scorer, config,
                                                              constraints.support_known, constraints.symmetry,
                                                              constraints.window)
                    if admissible(r[3])]
    if not results:
        return None
    results.sort(key=lambda item: -item[0])
    return final_fit(source, frame, results, targets, points[keep], scorer, config, constraints, admissible)


def search_clusters(source: ObjectCloud, frame: RGBDFrame, scene: tuple[np.ndarray, np.ndarray, np.ndarray],
                    scorer: SceneScorer, config: RegistrationConfig, constraints: SearchConstraints,
                    admissible: Callable[[np.ndarray], bool], rng: np.random.Generator
                    ) -> tuple[list[Placed], list[ObjectCloud]]:
    """Every admissible refined hypothesis of the clusters tried, with its cluster's number, and the clusters
    tried (as targets), in order; the search stops after the first cluster that reaches `accept_score`.
    scene: the scene cloud's points, colours and mask of the points above the support."""
    points, colors, keep = scene
    results: list[Placed] = []
    targets = []
    candidates = plausible_clusters(points, colors, keep, source, config, constraints.near)
    if constraints.region is not None:
        candidates = iter(in_region_first(list(candidates), points, frame, constraints.region))
    for number, index in enumerate(candidates):
        normals = estimate_normals(points[index], radius=3 * config.cloud.voxel, toward=frame.camera_position)
        # FPFH only when RANSAC runs (`register_to_cluster`)
        target = ObjectCloud(points[index], colors[index], normals, np.zeros((len(index), 0), np.float32))
        targets.append(target)
        for score, coverage, violation, T in register_to_cluster(source, target, scorer, config, rng,
                                                                  constraints.extra, constraints.search,
                                                                  constraints.support_known, admissible):
            if admissible(T):
                results.append((score, coverage, violation, T, number))
        if results and max(r[0] for r in results) >= config.acceptance.accept_score:
            break
    return results, targets


def final_fit(source: ObjectCloud, frame: RGBDFrame, results: list[Placed], targets: list[ObjectCloud],
              above: np.ndarray, scorer: SceneScorer, config: RegistrationConfig, constraints: SearchConstraints,
              admissible: Callable[[np.ndarray], bool]) -> Registration | None:
    """The registration from the ranked `results` (best first): the best few ranked again at the reference's
    full resolution, since the 1 cm clouds rank hypotheses a few hundredths apart in the wrong order at grazing
    views; the winner fitted by ICP at full resolution to the scene points `above` the support around it, and
    turned within the symmetry. None when its coverage is under `min_coverage`."""
    finalists = results[: config.final.final_candidates]
    full = parallel_map(lambda r: scorer(source, r[3])[0], finalists)
    best = finalists[int(np.argmax(full))]  # the first of equals, as max() took
    number, start = best[4], best[3]
    target = around_placement(source, start, above, frame, config) or targets[number]
    # the finest fit, for one hypothesis
    final_icp = replace(config, refine=replace(config.refine, icp_iterations=3 * config.refine.icp_iterations))
    # Only this fit leaves out the faces turned away from the camera (`faces_camera`).
    fine = icp_refine(source, target, start, final_icp, keep_height=constraints.support_known,
                      camera=frame.camera_position, final=True)
    score, coverage, violation, T = better(scorer, source, fine if admissible(fine) else start, start)
    if coverage < config.acceptance.min_coverage:
        return None
    if constraints.symmetry is not None:
        prefer = constraints.window.centre if constraints.window is not None else 0.0
        T = canonical(T, constraints.symmetry, prefer)
    return Registration(T, score, coverage, violation, number,
                        [(r[0], r[3]) for r in results[1:6] if r[1] >= config.acceptance.min_coverage])


def register_to_cluster(source: ObjectCloud, target: ObjectCloud, scorer: SceneScorer,
                        config: RegistrationConfig, rng: np.random.Generator,
                        extra: list[np.ndarray] | None = None, search: bool = True, support_known: bool = False,
                        admissible: Callable[[np.ndarray], bool] = lambda _T: True
                        ) -> list[Scored]:
    """Refined hypotheses for one cluster as (score, coverage, violation, T), best first, all on 1 cm clouds.

    The caller's extras and the yaw grid are scored first; the best `refine_top` get an ICP from the hypothesis
    itself and after a coarse ICP, and a new score. Only when none reaches `accept_score` are FPFH RANSAC's
    hypotheses (the target's FPFH computed here) refined the same way, since they rarely change the answer and the
    target's FPFH is costly. `register` refines only the final winner at full resolution. The pull-in runs on
    coarser clouds still (`pull_in_voxel`).
    """
    small_source, small_target = coarsened(source, 0.01), coarsened(target, 0.01)
    pull_voxel = coarse_voxel(source, config.refine.pull_in_voxel, config)
    pull_source, pull_target = coarsened(source, pull_voxel), coarsened(target, pull_voxel)

    def refine(hypotheses: list[np.ndarray]) -> list[Scored]:
        if support_known:  # reference and scene stand on the same table: no vertical offset (the contact cues'
            hypotheses = [on_support(T) for T in hypotheses]  # and FPFH's hypotheses carry one, ICP kept it)
        hypotheses = [T for T in hypotheses if admissible(T)]  # before ranking: refinement is spent on these only
        coarse = sorted(((scorer(small_source, T)[0], k) for k, T in enumerate(hypotheses)), reverse=True)

        def from_hypothesis(k: int) -> list[Scored]:
            pulled_in = icp_refine(pull_source, pull_target, hypotheses[k], config, True, support_known)
            return [better(scorer, small_source, icp_refine(small_source, small_target, start, config,
                                                            keep_height=support_known), start)
                    for start in (hypotheses[k], pulled_in)]

        best = [k for _, k in coarse[: config.refine.refine_top]]
        return [r for rs in parallel_map(from_hypothesis, best) for r in rs]

    hypotheses = list(extra or [])
    if search:
        window = admissible if isinstance(admissible, YawWindow) else None
        hypotheses += grid_hypotheses(source, target, scorer, config, support_known, window)
    refined = refine(hypotheses)
    if search and max((r[0] for r in refined), default=-np.inf) < config.acceptance.accept_score:
        target = replace(target, fpfh=compute_fpfh(target.points, target.normals, config.cloud.fpfh_radius))
        refined += refine(ransac_hypotheses(source, target, config, rng))
    return sorted(refined, key=lambda item: -item[0])


def on_support(T: np.ndarray) -> np.ndarray:
    """T without its vertical offset."""
    level = np.array(T, dtype=float)
    level[2, 3] = 0.0
    return level


def around_placement(source: ObjectCloud, T: np.ndarray, points: np.ndarray, frame: RGBDFrame,
                     config: RegistrationConfig) -> ObjectCloud | None:
    """The final ICP's target: the scene points (above the support) within 2 `icp_distance` of the reference
    placed by T, with normals; None when too few. Not the winner's cluster: the caller's hypotheses are tried on
    every cluster and scored against the image, which does not depend on the cluster, so a winner can carry a
    cluster far from where it puts the object, and colour clusters can split an object into parts (where the final
    ICP would find no correspondence). All points, not only those coloured like the reference: that was no
    better."""
    margin = 2 * config.refine.icp_distance
    placed = transform_points(T, source.points)
    box = np.all((points >= placed.min(axis=0) - margin) & (points <= placed.max(axis=0) + margin), axis=1)
    candidates = points[box]
    distance, _ = cKDTree(placed).query(candidates, distance_upper_bound=margin)
    near = candidates[np.isfinite(distance)]
    if len(near) < config.clusters.min_cluster_points:
        return None
    normals = estimate_normals(near, radius=3 * config.cloud.voxel, toward=frame.camera_position)
    return ObjectCloud(near, np.zeros_like(near), normals, np.zeros((len(near), 0), np.float32))


def flip_alternatives(source: ObjectCloud, target: ObjectCloud, T: np.ndarray, scorer: SceneScorer,
                      config: RegistrationConfig, keep_height: bool = False, symmetry: YawSymmetry | None = None,
                      window: YawWindow | None = None) -> list[Scored]:
    """The winner turned by 90, 180 and 270 degrees about its centre and also shifted along the object's own
    axes, each searched locally and refined on 1 cm clouds. Box-like objects fit their own quarter turns well, so
    the turns are always compared explicitly; and a quarter turn that keeps the visible face in place moves an
    oblong object's centre by the difference of its half-lengths (several centimetres), beyond the local search.
    Turns of the reference's own `symmetry` look the same and are not tried, nor turns that leave the yaw
    `window` by more than the local search and ICP can bring back (two coarse yaw steps), since the caller drops
    what ends outside it."""
    turns = [turn for turn in (0.5 * np.pi, np.pi, 1.5 * np.pi) if symmetry is None or not (
        symmetry.order == 0 or np.any(angle_between(symmetry.turns(), turn) < 1e-6))]
    if window is not None:
        reach = 2 * (2 * np.pi / config.coarse.yaw_steps)
        wider = YawWindow(window.centre, window.half_width + reach)
        turns = [turn for turn in turns if wider.allows(np.array([yaw_of(T[:3, :3]) + turn]))[0]]
    if not turns:
        return []
    pivot = source.points.mean(axis=0)
    centre = T[:3, :3] @ pivot + T[:3, 3]
    small = coarsened(source, config.coarse.grid_voxel)
    small_source, small_target = coarsened(source, 0.01), coarsened(target, 0.01)
    axes, half_lengths = footprint_axes(source.points)
    offset = abs(half_lengths[0] - half_lengths[1])
    steps = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * offset
    world_axes = T[:3, :3] @ axes  # (3, 2): the object's footprint axes in the scene
    shifts = np.array([a * world_axes[:, 0] + b * world_axes[:, 1] for a in steps for b in steps])
    yaw_step = 2 * np.pi / config.coarse.yaw_steps

    def turned(turn: float) -> Scored:
        R = rotation_about_z(turn) @ T[:3, :3]
        placements = yaw_placements(np.array([-yaw_step, 0.0, yaw_step]), centre + shifts, pivot, base=R)
        scores = scorer.many(small.points, small.colors, placements, config.coarse.grid_margin)
        start = local_search(small, placements[int(np.argmax(scores))], pivot, scorer, config)
        refined = icp_refine(small_source, small_target, start, config, keep_height=keep_height)
        return better(scorer, small_source, refined, start)

    return parallel_map(turned, turns)


def footprint_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The principal axes of the points' footprint on the table, (3, 2) with zero z, and the half-lengths along
    them."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov(xy.T))
    projected = xy @ vectors
    half_lengths = (projected.max(axis=0) - projected.min(axis=0)) / 2
    return np.vstack([vectors, np.zeros((1, 2))]), half_lengths
