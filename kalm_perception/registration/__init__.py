"""Object-level registration for wide baselines, with an upright prior and flip rejection.

The scene is reduced to object clusters (`scene`): points above the support plane (the cell's fixed table height
when known, else the highest large horizontal RANSAC plane), coloured like the reference (shading-invariant
chromaticity), then all of them, clustered with DBSCAN (Open3D). Rotations are yaw-only (`yaw`: objects rest on
the table; on a known table, without a vertical offset). For each plausible cluster the reference is placed on a
yaw x translation grid over the cluster's footprint, all cells scored against the image at once (vectorised), the
best distinct cells searched locally on a finer grid (`hypotheses`), then refined with point-to-plane ICP (Open3D)
re-projected to yaw-only (`icp`); where that does not reach `accept_score`, FPFH RANSAC (4-DoF) adds hypotheses;
the winner's quarter turns (those the yaw window can admit) are always compared; the winner gets a final
point-to-plane, then plane-to-plane (generalized), ICP at full resolution (`search`, the entry points). The score
is image-based (`scoring`); a yaw-symmetric reference's registrations are turned to a canonical yaw (`symmetry`).
Settings by stage: `config`. Clouds: `clouds`.
"""
