"""The registration's settings, grouped by the stage that reads them (`RegistrationConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any


@dataclass(frozen=True)
class CloudConfig:
    """Object and scene clouds."""

    voxel: float = 0.005
    fpfh_radius: float = 0.025
    max_depth: float = 3.5


@dataclass(frozen=True)
class SupportConfig:
    """The support plane (table) under the objects (`remove_support_planes`)."""

    plane_distance: float = 0.006
    plane_min_points: int = 400
    up_tolerance_deg: float = 15.0
    max_planes: int = 3


@dataclass(frozen=True)
class ClusterConfig:
    """The scene's object clusters (`plausible_clusters`)."""

    cluster_eps: float = 0.012
    min_cluster_points: int = 60
    size_range: tuple[float, float] = (0.25, 3.0)  # cluster diagonal / reference diagonal
    max_clusters: int = 5
    chroma_tolerance: float = 0.04  # shading-invariant colour distance for the object's points


@dataclass(frozen=True)
class CoarseSearchConfig:
    """The yaw x translation grid and its local search (`grid_hypotheses`, `local_search`)."""

    yaw_steps: int = 24
    grid_step: float = 0.03
    grid_voxel: float = 0.025
    # At run time a small reference that registers under accept_score is searched again on a grid of at most its
    # diagonal over these (`scaled_grid`, `KeypointDetector.detect`).
    grid_step_diagonals: float = 10.0
    grid_voxel_diagonals: float = 12.0
    grid_keep: int = 3
    grid_margin: float = 0.035


@dataclass(frozen=True)
class RansacConfig:
    """FPFH RANSAC's hypotheses, where the grid does not register (`ransac_hypotheses`)."""

    ransac_samples: int = 1500
    ransac_keep: int = 6
    inlier_distance: float = 0.01


@dataclass(frozen=True)
class RefinementConfig:
    """The hypotheses' ICP on coarse clouds (`register_to_cluster`, `icp_refine`)."""

    refine_top: int = 2
    icp_distance: float = 0.015
    icp_iterations: int = 10
    # ICP stops once an iteration changes fitness and RMSE by less than this (relative; Open3D's default): a looser
    # one is faster but leaves some fusion scores under fuse_score.
    icp_convergence: float = 1e-6
    # The coarse pull-in ICPs run on the reference at this voxel, or finer for a small reference (`coarse_voxel`).
    pull_in_voxel: float = 0.025
    icp_score_drop: float = 0.1  # an ICP result scoring this much below its start is dropped (`better`)


@dataclass(frozen=True)
class FinalFitConfig:
    """The winner's ranking and fit at the reference's full resolution (`register_with`)."""

    final_candidates: int = 4  # the best hypotheses ranked again at full resolution
    # The final fit's plane-to-plane (generalized ICP) stage after its point-to-plane one: at most this many
    # iterations (`icp_refine`; 0: none); most fits have converged by then.
    generalized_icp_iterations: int = 15


@dataclass(frozen=True)
class ScoringConfig:
    """The image-based score of a placement (`SceneScorer`)."""

    colour_tolerance: float = 0.3   # RGB distance in [0, 1] units
    hue_tolerance_deg: float = 12.0  # ... or both saturated and this close in hue (`colours_agree`)
    free_space_margin: float = 0.015
    free_space_weight: float = 1.0
    self_occlusion_margin: float = 0.03  # a reference point this far behind its own nearer surface is not scored
    # Colours are matched up to per-channel gains within [1 / this, this], fitted per placement (`colour_gains`;
    # 0: as they are). The search runs without; at run time a frame that registers under accept_score is
    # registered again with `relight_gain_limit` (`KeypointDetector.register_lit`; 0: never), since a dimmed or
    # tinted light moves every colour off the demos' and nothing registers.
    colour_gain_limit: float = 0.0
    relight_gain_limit: float = 3.0


@dataclass(frozen=True)
class AcceptanceConfig:
    """How good a registration must be to count."""

    min_score: float = 0.35
    min_coverage: float = 0.15
    # A cluster registered this well ends the search (clusters go largest first): as accurate as a higher bar, and
    # fewer clusters are searched.
    accept_score: float = 0.45
    # A demo registered at least this well adds its view to the fused reference: fusing weaker registrations
    # blurs the reference and the keypoints drift.
    fuse_score: float = 0.8


@dataclass(frozen=True)
class WindowConfig:
    """Where the search may place the object: contact cues, the demos' yaw and position windows, the scene crop."""

    contact_tolerance: float = 0.04  # a registration must carry the seed's contact cue this close (m)
    # At run time the object turns at most this much beyond the yaws it had across the demos (negative: any yaw),
    # since box-like objects fit their own quarter and half turns nearly as well as the truth.
    yaw_margin_deg: float = 45.0
    # ... and its reference centre stays within this much (m, on the table) of where the demos had it (negative:
    # anywhere): a look-alike elsewhere in view (the arm's red links for a red button) is never tried.
    position_margin: float = 0.15
    # With a demo's contact cue, only clusters with a point within this plus the reference's diagonal of it (m).
    contact_radius: float = 0.08
    # The run-time search voxelises only the scene this far (m) beyond where the position window lets the reference
    # reach (`scene_crop`; negative: the whole view).
    crop_margin: float = 0.05


@dataclass(frozen=True)
class RegistrationConfig:
    """Every stage's settings. `settings()` / `with_settings()` read and write them by field name alone (the
    names are unique across stages): a skill's skill.json records them so, and benchmarks override them so."""

    cloud: CloudConfig = field(default_factory=CloudConfig)
    support: SupportConfig = field(default_factory=SupportConfig)
    clusters: ClusterConfig = field(default_factory=ClusterConfig)
    coarse: CoarseSearchConfig = field(default_factory=CoarseSearchConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    refine: RefinementConfig = field(default_factory=RefinementConfig)
    final: FinalFitConfig = field(default_factory=FinalFitConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    windows: WindowConfig = field(default_factory=WindowConfig)

    def settings(self) -> dict[str, Any]:
        """Every stage's fields by name, in stage order."""
        return {f.name: getattr(stage, f.name) for stage in self._stages().values() for f in fields(stage)}

    def with_settings(self, **settings: Any) -> RegistrationConfig:
        """This config with the named fields replaced, each in the stage that holds it (what `settings()` gives,
        also read back from JSON); a name no stage has raises a TypeError naming it."""
        stages = self._stages()
        owner = {f.name: name for name, stage in stages.items() for f in fields(stage)}
        unknown = sorted(set(settings) - set(owner))
        if unknown:
            raise TypeError(f"not a RegistrationConfig field: {', '.join(unknown)}")
        changed: dict[str, dict[str, Any]] = {}
        for key, value in settings.items():
            if isinstance(getattr(stages[owner[key]], key), tuple):
                value = tuple(value)  # JSON gives lists
            changed.setdefault(owner[key], {})[key] = value
        return replace(self, **{name: replace(stages[name], **values) for name, values in changed.items()})

    def _stages(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
