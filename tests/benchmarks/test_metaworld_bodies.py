"""The task's object and moving part come from the MjModel: the stock Meta-World records agree, and any model
with a robot, scenery and articulated or free objects gives the articulated one."""

import mujoco
import numpy as np
import pytest

from benchmarks.metaworld_bodies import keypoint_shares, task_bodies

ROBOT = """<body name="robot"><joint name="j0" type="hinge"/><geom size="0.05"/>
  <body name="hand"><joint name="j1" type="hinge"/><geom size="0.02"/></body></body>"""
SCENERY = """<body name="wall"><geom type="box" size="0.1 0.1 0.1"/></body>"""
FREE = """<body name="puck" pos="0.5 0 0"><freejoint/><geom size="0.03"/></body>"""
CABINET = """<body name="cabinet" pos="-0.5 0 0"><geom type="box" size="0.2 0.2 0.2"/>
  <body name="door"><joint name="hinge" type="hinge"/><geom type="box" size="0.2 0.01 0.2"/>
    <body name="knob"><geom size="0.01"/></body></body></body>"""


def model(*bodies: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(
        f"""<mujoco><worldbody>{''.join(bodies)}</worldbody>
        <actuator><motor joint="j0"/></actuator></mujoco>""")


def names(m, ids):
    return sorted(m.body(b).name for b in ids)


def test_the_articulated_object_is_chosen_over_the_robot_scenery_and_a_free_object():
    m = model(ROBOT, SCENERY, FREE, CABINET)
    found = task_bodies(m)
    assert m.body(found.root).name == "cabinet"
    assert names(m, found.object) == ["cabinet", "door", "knob"]
    assert names(m, found.moving) == ["door", "knob"]  # the hinge's body and what it carries
    assert keypoint_shares(np.array([m.body("knob").id, m.body("cabinet").id, -1, m.body("wall").id]), found) == \
        {"on_moving": 0.25, "on_object": 0.5}


def test_without_an_articulated_object_the_free_one_is_the_object_and_nothing_else_fits_is_an_error():
    m = model(ROBOT, SCENERY, FREE)
    found = task_bodies(m)
    assert m.body(found.root).name == "puck" and found.moving == frozenset()
    with pytest.raises(ValueError, match="no articulated or free object under the world.*robot, wall"):
        task_bodies(model(ROBOT, SCENERY))


@pytest.mark.parametrize(("env_name", "part"), [("drawer-open-v3", "drawer_link"), ("lever-pull-v3", "lever_link1"),
                                                ("button-press-topdown-v3", "button")])
def test_the_stock_task_records_agree_with_the_model(env_name, part):
    """The hand-kept records of kalm_envs name the root the model gives; their keypoints' bodies are all in the
    object, and the moving part is the articulated body, without the root that supports it."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from kalm_envs.metaworld.tasks import TASKS

    record = next(t for t in TASKS.values() if t.env_name == env_name)
    env = ALL_V3_ENVIRONMENTS[env_name]()
    try:
        m = env.unwrapped.model
        found = task_bodies(m)
        assert m.body(found.root).name == record.object_body
        assert {k.body for k in record.keypoints} <= set(names(m, found.object))
        assert names(m, found.moving) == [part]
    finally:
        env.close()
