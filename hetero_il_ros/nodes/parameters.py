"""The settings' declarations (app/settings.py) bound to ROS parameters: ranges, choices and read-only.

A range becomes an IntegerRange/FloatingPointRange (ROS refuses a value outside it, at start-up
and on `ros2 param set`); choices and rules (a task gymnasium has) are stated in the description and
as the descriptor's additional constraints (`ros2 param describe` prints them) and checked here; a setting
that is read once is read-only, so `ros2 param set` says it failed instead of seeming to work.
"""

from __future__ import annotations

import sys

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from hetero_il_ros.app.settings import Declared, SettingError, declared

INT_MAX = 2**63 - 1  # ROS integer parameters are int64


def descriptor(d: Declared) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=d.describe(), read_only=d.read_once, additional_constraints=d.listed())
    if d.low is not None or d.high is not None:
        if isinstance(d.default, int) and not isinstance(d.default, bool):
            low, high = (
                int(d.low if d.low is not None else -INT_MAX - 1),
                int(d.high if d.high is not None else INT_MAX),
            )
            desc.integer_range = [IntegerRange(from_value=low, to_value=high, step=0)]
        else:
            low = float(d.low) if d.low is not None else -sys.float_info.max
            high = float(d.high) if d.high is not None else sys.float_info.max
            desc.floating_point_range = [FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    return desc


def declare_settings(node: Node, cls: type, **defaults):
    """Declare every setting of `cls` as a parameter of `node` (defaults: a node's own default for
    some); the settings as set, or SettingError naming the node, the parameter and what it may be."""
    where = f"node {node.get_fully_qualified_name()}"
    values = {}
    for d in declared(cls):
        default = defaults.get(d.name, d.default)
        ros_default = list(default) if isinstance(default, tuple) else default
        try:
            value = node.declare_parameter(d.name, ros_default, descriptor(d)).value
        except (InvalidParameterValueException, InvalidParameterTypeException) as err:
            raise SettingError(
                f"{where} {d.name}: {err}; it must be {d.constraint() or type(d.default).__name__}"
            ) from err
        values[d.name] = d.check(tuple(value) if isinstance(default, tuple) else value, where)
    return cls(**values)
