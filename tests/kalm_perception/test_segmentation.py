import numpy as np
import pytest

from kalm_perception.segmentation import (
    OfflineSegmenter,
    SamSegmenter,
    ScoredMask,
    SegmentationConfigError,
    filter_masks,
    make_segmenter,
)
from tests.kalm_perception.perception_scenes import object_pose, orbit, render


def test_offline_region_growing_segments_the_prompted_part():
    frame, local = render(orbit(-60, 45), object_pose())
    # Prompt on the blue box (object x > 0.08); its mask must stay on the object.
    blue = np.isfinite(local).all(axis=2) & (np.nan_to_num(local[..., 0]) > 0.09)
    v, u = np.nonzero(blue)
    prompt = np.array([[u[len(u) // 2], v[len(v) // 2]]])
    masks = filter_masks(OfflineSegmenter().segment(frame, prompt), min_score=0.0)
    assert masks
    best = masks[0].mask
    assert best[prompt[0, 1], prompt[0, 0]]
    on_object = np.isfinite(local).all(axis=2)
    assert on_object[best].mean() > 0.95
    assert all(0.0 <= m.score <= 1.0 for m in masks)


def test_filter_masks_drops_low_scores_and_overlaps():
    base = np.zeros((20, 20), bool)
    base[2:12, 2:12] = True
    shifted = np.roll(base, 1, axis=1)
    other = np.zeros_like(base)
    other[14:19, 14:19] = True
    kept = filter_masks([ScoredMask(base, 0.9, (5, 5)), ScoredMask(shifted, 0.8, (5, 5)),
                         ScoredMask(other, 0.3, (15, 15))], min_score=0.5, min_area=5)
    assert len(kept) == 1 and kept[0].score == 0.9


def test_sam_code_path_with_a_tiny_random_model(tmp_path):
    from transformers import SamConfig, SamModel
    from transformers.models.sam.configuration_sam import SamVisionConfig

    vision = SamVisionConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=64,
                             patch_size=16, output_channels=32, global_attn_indexes=[0], window_size=2,
                             mlp_dim=64, num_pos_feats=16)
    config = SamConfig(vision_config=vision.to_dict(),
                       prompt_encoder_config={"hidden_size": 32, "image_size": 64, "patch_size": 16,
                                              "mask_input_channels": 4},
                       mask_decoder_config={"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                                            "mlp_dim": 64, "iou_head_hidden_dim": 32})
    SamModel(config).save_pretrained(tmp_path)
    segmenter = make_segmenter(f"sam:{tmp_path}")
    assert isinstance(segmenter, SamSegmenter)
    frame, _ = render(orbit(-60, 45), object_pose())
    masks = segmenter.segment(frame, np.array([[80, 60], [30, 90]]))
    assert len(masks) == 6  # 3 multimask outputs per prompt
    assert all(m.mask.shape == frame.shape and 0.0 <= m.score <= 1.0 for m in masks)


def test_unknown_segmenter_is_named(tmp_path):
    with pytest.raises(SegmentationConfigError, match="unknown segmenter"):
        make_segmenter("grabcut")
    with pytest.raises(SegmentationConfigError, match="has no config.json"):
        make_segmenter(f"sam:{tmp_path}")
