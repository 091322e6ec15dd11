"""kalm_cell.ros_runtime.declare: parameters with descriptions, integers for floats, named type errors."""

from __future__ import annotations

import pytest


@pytest.fixture
def node_with(ros):
    import rclpy
    from rclpy.parameter import Parameter

    made = []

    def make(**overrides):
        node = rclpy.create_node(f"runtime_test_{len(made)}", context=ros.context,
                                 parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        made.append(node)
        return node

    yield make
    for node in made:
        node.destroy_node()


def test_a_float_parameter_takes_an_integer(node_with):
    from kalm_cell.ros_runtime import declare

    node = node_with(camera_rate=10)
    value = declare(node, "camera_rate", 30.0, "Hz of frames")
    assert value == 10.0 and isinstance(value, float)
    assert node.get_parameter("camera_rate").value == 10.0
    assert isinstance(node.get_parameter("camera_rate").value, float)
    assert node.describe_parameter("camera_rate").description == "Hz of frames"


def test_defaults_and_other_types_are_kept(node_with):
    from kalm_cell.ros_runtime import declare

    node = node_with()
    assert declare(node, "rate", 30.0, "Hz") == 30.0
    assert declare(node, "name", "base", "frame") == "base"
    assert declare(node, "count", 16, "candidates") == 16


@pytest.mark.parametrize(("default", "given"), [(30.0, "fast"), (30.0, True), (16, "many"), ("base", 3)])
def test_a_wrong_type_is_an_error_naming_the_parameter(node_with, default, given):
    from kalm_cell.ros_runtime import declare

    node = node_with(setting=given)
    with pytest.raises(ValueError, match="parameter setting"):
        declare(node, "setting", default, "a setting")
