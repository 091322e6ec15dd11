"""Proposal backends: the offline contact cue and the OpenAI-compatible VLM against a stub server."""

import numpy as np
import pytest

from kalm_perception.geometry import transform_points
from kalm_perception.proposal import (
    Demo,
    Grid,
    OfflineProposer,
    OpenAIProposer,
    ProposalError,
    find_contacts,
    make_locator,
    make_proposer,
)
from tests.kalm_perception.perception_scenes import object_pose, orbit, render
from tests.kalm_perception.stub_vlm import StubChat


def demo_touching(point, closes=True):
    frame, _ = render(orbit(-60, 45), object_pose(), name="seed")
    start = point + np.array([0.0, -0.3, 0.3])
    path = np.linspace(start, point, 30)
    path = np.concatenate([path, path[::-1]])
    gripper = np.zeros(len(path))
    if closes:
        gripper[30:] = 1.0
    return Demo(frame, path, gripper if closes else None, name="seed demo")


def test_offline_contact_is_where_the_gripper_closes_and_picks_its_cell():
    handle = np.array([0.0, -0.07, 0.06])
    demo = demo_touching(handle)
    contact = find_contacts(demo)[0]
    assert contact.cue == "gripper closes" and np.linalg.norm(contact.position - handle) < 0.02
    proposer = OfflineProposer(Grid(4, 4))
    proposal = proposer.propose_cells(demo, "open the drawer", 0)
    uv = transform_points(np.linalg.inv(demo.frame.T_world_cam), handle[None])[0]
    pixel = demo.frame.K @ (uv / uv[2])
    assert proposal.cells == [Grid(4, 4).cell_of(demo.frame.shape, pixel[:2])]
    wider = proposer.propose_cells(demo, "open the drawer", 1)
    assert set(proposal.cells) < set(wider.cells)


def test_offline_without_gripper_uses_the_nearest_approach():
    demo = demo_touching(np.array([0.1, -0.06, 0.05]), closes=False)
    contact = find_contacts(demo)[0]
    assert contact.cue == "nearest approach"
    assert np.linalg.norm(contact.position - np.array([0.1, -0.06, 0.05])) < 0.02


def test_a_gripper_closing_away_from_the_scene_is_no_contact():
    """A pushing expert closes its fingers at the start, far from everything: the push is the contact."""
    target = np.array([0.1, -0.06, 0.05])
    demo = demo_touching(target, closes=False)
    closed_early = np.zeros(len(demo.ee_positions))
    closed_early[2:] = 1.0
    contact = find_contacts(Demo(demo.frame, demo.ee_positions, closed_early, name="push demo"))[0]
    assert np.linalg.norm(contact.position - target) < 0.02  # not the scene point nearest the start


def proposer(url, timeout=5.0):
    return OpenAIProposer("stub-vlm", base_url=url, api_key_env="KALM_TEST_KEY", timeout=timeout, grid=Grid(4, 4))


GOOD_CELLS = 'The drawer is green; its handle is the white bar.\n```json\n{"object": "drawer", "part": "handle", ' \
             '"cells": ["B2", "b3"]}\n```'


def test_vlm_good_answers_cells_then_mask_in_one_conversation(stub):
    StubChat.replies = [GOOD_CELLS, 'Mask 2 covers the handle.\n```json\n{"mask": 2}\n```']
    vlm = proposer(stub)
    demo = demo_touching(np.array([0.0, -0.07, 0.06]))
    proposal = vlm.propose_cells(demo, "open the drawer", 0)
    assert proposal.cells == ["B2", "B3"] and "handle" in proposal.rationale
    masks = [np.zeros(demo.frame.shape, bool) for _ in range(3)]
    for k, m in enumerate(masks):
        m[10 * k:10 * k + 5, :5] = True
    choice = vlm.choose_mask(demo.frame, masks, "open the drawer")
    assert choice.index == 1
    second = StubChat.requests[1]["body"]["messages"]
    assert [m["role"] for m in second] == ["user", "assistant", "user"]  # same conversation
    assert second[0]["content"][1]["image_url"]["url"].startswith("data:image/png;base64,")
    assert StubChat.requests[0]["auth"] == "Bearer sk-secret-value"


def test_vlm_malformed_json_is_retried_with_the_reason(stub):
    StubChat.replies = ['```json\n{"cells": ["B2",]}\n```', '```json\n{"cells": ["Z9"]}\n```', GOOD_CELLS]
    vlm = proposer(stub)
    proposal = vlm.propose_cells(demo_touching(np.array([0.0, -0.07, 0.06])), "open the drawer", 0)
    assert proposal.cells == ["B2", "B3"]
    retry = StubChat.requests[1]["body"]["messages"][-1]["content"][0]["text"]
    assert "invalid" in retry and "JSON does not parse" in retry
    assert "outside the 4x4 grid" in StubChat.requests[2]["body"]["messages"][-1]["content"][0]["text"]


def test_vlm_http_500_and_timeout_fail_with_every_reason_and_no_key(stub):
    StubChat.replies = [500, 500, 1.5]
    vlm = proposer(stub, timeout=0.5)
    with pytest.raises(ProposalError) as error:
        vlm.propose_cells(demo_touching(np.array([0.0, -0.07, 0.06])), "open the drawer", 0)
    message = str(error.value)
    assert "attempt 1: HTTP 500" in message and "attempt 2: HTTP 500" in message
    assert "attempt 3: no answer within" in message
    assert "sk-secret-value" not in message


def test_vlm_without_key_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("KALM_TEST_KEY", raising=False)
    vlm = OpenAIProposer("m", base_url="http://127.0.0.1:9/v1", api_key_env="KALM_TEST_KEY")
    with pytest.raises(ProposalError, match="KALM_TEST_KEY is not set"):
        vlm.propose_cells(demo_touching(np.array([0.0, -0.07, 0.06])), "t", 0)


def test_only_a_vlm_backend_has_a_run_time_query():
    assert make_locator("offline") is None and make_locator("") is None
    locator = make_locator("openai:stub-vlm", "http://127.0.0.1:9/v1")
    assert isinstance(locator, OpenAIProposer) and locator.base_url == "http://127.0.0.1:9/v1"


def test_unknown_backend_is_named():
    with pytest.raises(ValueError, match="unknown proposal backend 'gpt'"):
        make_proposer("gpt")
