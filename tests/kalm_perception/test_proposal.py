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
from tests.kalm_perception.perception_scenes import Part, clutter_mask, object_pose, orbit, render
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


CASE = Part((0.16, 0.10, 0.10), (-0.08, -0.05, 0.0), (60, 180, 75))
FRONT = Part((0.14, 0.02, 0.08), (-0.07, -0.07, 0.01), (0, 130, 200))  # the drawer's front, pulled along -y
ARM = Part((0.03, 0.03, 0.3), (0.1, 0.1, 0.12), (200, 30, 30))  # in the last frame only, above the case
BEAM = Part((0.03, 0.25, 0.03), (-0.015, -0.38, 0.3), (200, 30, 30))  # the arm at the start, from the gripper


def drawer_demo(pulled: float = 0.08, last: bool = True, arm: bool = False):
    """A drawer whose front is pulled `pulled` along -y by the end of the demo; the last frame also shows an arm
    above the case, and with `arm` the first frame shows the arm reaching from the gripper's start."""
    camera = orbit(-60, 45)
    frame, local = render(camera, object_pose(), parts=[CASE, FRONT], name="drawer", clutter=[BEAM] if arm else [])
    moved = Part(FRONT.size, (FRONT.offset[0], FRONT.offset[1] - pulled, FRONT.offset[2]), FRONT.colour)
    final, _ = render(camera, object_pose(), parts=[CASE, moved], clutter=[ARM], name="drawer last")
    handle = np.array([0.0, -0.07, 0.05])
    path = np.concatenate([np.linspace(handle + [0.0, -0.3, 0.3], handle, 30), handle + np.linspace(0, -pulled, 10)[
        :, None] * [0.0, 1.0, 0.0]])
    gripper = np.r_[np.zeros(30), np.ones(10)]
    front = np.isfinite(local).all(axis=2) & (local[..., 1] < -0.0505)
    return Demo(frame, path, gripper, "drawer demo", final if last else None), front, np.isfinite(local).all(axis=2)


def test_what_moved_during_the_demo_is_the_drawer_front_not_its_case():
    from kalm_perception.proposal import moving_pixels

    demo, front, whole = drawer_demo()
    moved = moving_pixels(demo)
    assert front.sum() > 200 and moved.sum() > 0.5 * front.sum()
    assert (moved & front).sum() >= 0.8 * moved.sum()  # mostly the front; the arm hides little of the case
    assert moving_pixels(drawer_demo(last=False)[0]) is None
    reaching = drawer_demo(arm=True)[0]
    beam = clutter_mask(reaching.frame, render(orbit(-60, 45), object_pose(), parts=[CASE, FRONT],
                                               clutter=[BEAM])[1])
    assert beam.sum() > 50 and not (moving_pixels(reaching) & beam).any()  # the arm is no part that moved
    still = Demo(demo.frame, demo.ee_positions, demo.gripper_closed, "still", demo.frame)
    assert moving_pixels(still).sum() == 0
    small = Demo(demo.frame, demo.ee_positions, demo.gripper_closed, "odd camera",
                 type(demo.frame)(demo.frame.rgb[::2, ::2], demo.frame.depth[::2, ::2], demo.frame.K,
                                  demo.frame.T_world_cam))
    with pytest.raises(ProposalError, match="odd camera: the last frame is 80x60, the first 160x120"):
        moving_pixels(small)


def test_the_offline_proposer_prompts_on_and_picks_the_part_that_moved_with_its_support():
    """Masks offered: the whole drawer (case and front), the case without the front, the front, and a patch around
    the contact across front and case. With the last frame the front is chosen (the part that moved) and the whole
    drawer as its support; prompts lie on the front. The contact rule alone picks the smallest mask holding the
    contact, the patch, whatever moved."""
    demo, front, whole = drawer_demo()
    proposer = OfflineProposer(Grid(4, 4))
    proposal = proposer.propose_cells(demo, "open the drawer", 0)
    assert len(proposal.prompt_pixels) == proposer.prompts_on_motion
    assert all(front[v, u] for u, v in proposal.prompt_pixels)
    assert "pixels near it moved by the end of the demo" in proposal.rationale
    u, v = proposal.contact_pixel
    patch = np.zeros_like(whole)
    patch[v - 6: v + 7, u - 6: u + 7] = True
    masks = [whole, whole & ~front, front, patch & whole]
    assert 60 <= masks[3].sum() < front.sum() and (masks[3] & ~front).any()
    choice = proposer.choose_mask(demo.frame, masks, "open the drawer")
    assert (choice.index, choice.support) == (2, 0) and "moved during the demo" in choice.rationale

    uncut = proposer.choose_mask(demo.frame, [whole, whole & ~front], "open the drawer")  # one colour: no front
    assert (uncut.index, uncut.support) == (0, 0) and "moved pixels are the part" in uncut.rationale
    assert (uncut.part & front).sum() >= 0.8 * uncut.part.sum() and uncut.part.sum() >= 60

    blind = OfflineProposer(Grid(4, 4))
    blind.propose_cells(drawer_demo(last=False)[0], "open the drawer", 0)
    contact_rule = blind.choose_mask(demo.frame, masks, "open the drawer")
    assert (contact_rule.index, contact_rule.support) == (3, None)


def test_with_a_vlm_the_sentence_picks_the_part_and_what_moved_is_only_a_hint(stub):
    """The cells that moved go into the prompt beside the task's words; the cells the model answers are the
    proposal, even where nothing moved (the sentence names the part)."""
    StubChat.replies = [GOOD_CELLS]
    demo, front, _ = drawer_demo()
    vlm = proposer(stub)
    moved = vlm.moved_cells(demo)
    assert moved and all(front[Grid(4, 4).region(front.shape, [c])].any() for c in moved)
    proposal = vlm.propose_cells(demo, "open the drawer by its handle", 0)
    text = StubChat.requests[0]["body"]["messages"][0]["content"][0]["text"]
    assert 'Task: "open the drawer by its handle"' in text and f"cells {', '.join(moved)} moved" in text
    assert proposal.cells == ["B2", "B3"]
    StubChat.replies = [GOOD_CELLS]
    proposer(stub).propose_cells(drawer_demo(last=False)[0], "open the drawer", 0)
    assert "moved" not in StubChat.requests[-1]["body"]["messages"][0]["content"][0]["text"]
