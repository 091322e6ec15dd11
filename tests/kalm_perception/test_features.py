import numpy as np
import pytest

from kalm_perception.features import (
    Dinov2Backend,
    FeatureCache,
    FeatureConfigError,
    XFeatBackend,
    make_descriptor_backend,
)
from tests.kalm_perception.perception_scenes import object_pose, orbit, render


@pytest.fixture(scope="module")
def frame():
    return render(orbit(-60, 45), object_pose())[0]


def test_xfeat_loads_its_shipped_weights_and_gives_unit_pixel_descriptors(frame):
    descriptors = XFeatBackend().describe(frame.rgb)
    assert descriptors.dim == 64
    sampled = descriptors.sample(np.array([[0.0, 0.0], [80.5, 60.0], [159.0, 119.0]]))
    assert np.allclose(np.linalg.norm(sampled, axis=1), 1.0, atol=1e-5)
    dense = descriptors.dense()
    assert dense.shape == (120, 160, 64)
    # Different image content gives different descriptors (the weights are real, not a constant map).
    assert np.mean(np.sum(dense[60, 20:140] * dense[60, 20:140][::-1], axis=1)) < 0.95


def test_dinov2_from_a_local_folder(tmp_path, frame):
    from transformers import Dinov2Config, Dinov2Model

    config = Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                          patch_size=14, image_size=56)
    Dinov2Model(config).save_pretrained(tmp_path)
    backend = make_descriptor_backend(f"dinov2:{tmp_path}")
    assert isinstance(backend, Dinov2Backend)
    backend.short_side = 56
    descriptors = backend.describe(frame.rgb)
    assert descriptors.dim == 32
    assert descriptors.coarse.shape[1:] == (4, 5)  # 56 / 14 rows, 75 / 14 columns rounded
    assert np.allclose(np.linalg.norm(descriptors.sample(np.array([[10.0, 10.0]])), axis=1), 1.0, atol=1e-5)


def test_unknown_or_missing_feature_backends_are_named(tmp_path):
    with pytest.raises(FeatureConfigError, match="unknown feature backend 'sift'"):
        make_descriptor_backend("sift")
    with pytest.raises(FeatureConfigError, match="has no config.json"):
        make_descriptor_backend(f"dinov2:{tmp_path / 'nowhere'}")


def test_cache_computes_each_image_once(frame):
    cache = FeatureCache(XFeatBackend(), capacity=2)
    first = cache.get(frame)
    again = cache.get(frame)
    assert first is again and cache.misses == 1
    other = render(orbit(0, 45), object_pose())[0]
    cache.get(other)
    assert cache.misses == 2
    assert first.geometry.fpfh.shape[1] == 33
    assert (first.geometry.pixel_voxel[frame.valid] >= 0).all()
