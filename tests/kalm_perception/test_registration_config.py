"""RegistrationConfig: stages of their own, read and written by field name (skill.json, benchmarks' overrides)."""

import json
from dataclasses import fields

import pytest

from kalm_perception.registration.config import (
    AcceptanceConfig,
    CloudConfig,
    ClusterConfig,
    RegistrationConfig,
    ScoringConfig,
    SupportConfig,
)

CONFIG = RegistrationConfig(cloud=CloudConfig(voxel=0.006, fpfh_radius=0.03),
                            support=SupportConfig(plane_min_points=100),
                            clusters=ClusterConfig(min_cluster_points=30, size_range=(0.3, 2.0)))


def test_settings_name_every_stage_field_once_and_read_back_from_json():
    settings = CONFIG.settings()
    stages = [getattr(CONFIG, stage.name) for stage in fields(CONFIG)]
    assert len(settings) == sum(len(fields(stage)) for stage in stages)
    assert settings["voxel"] == 0.006 and settings["min_cluster_points"] == 30
    assert RegistrationConfig().with_settings(**json.loads(json.dumps(settings))) == CONFIG  # lists back to tuples


def test_with_settings_replaces_each_field_in_the_stage_that_holds_it():
    config = RegistrationConfig().with_settings(accept_score=0.6, voxel=0.01, fpfh_radius=0.04)
    assert config.acceptance == AcceptanceConfig(accept_score=0.6)
    assert config.cloud == CloudConfig(voxel=0.01, fpfh_radius=0.04)
    assert config.scoring == ScoringConfig() and config.support == SupportConfig()
    with pytest.raises(TypeError, match="not a RegistrationConfig field: no_such_field"):
        RegistrationConfig().with_settings(no_such_field=1.0)
