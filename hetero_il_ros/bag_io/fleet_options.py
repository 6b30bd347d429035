"""How a fleet's bags are read: the one declaration of every fleet-description setting.

Each field of `FleetOptions` is at once a `fleet.yaml` key, a `hetero-il` flag (`--state-topic` for
`state_topic`) and a ROS parameter of the ingest and oracle nodes, bound here from the field's
metadata so that the three never drift apart. Precedence: the defaults below, then the fleet's
`fleet.yaml`, then what the user gave on the command line (or as a node parameter that differs
from its default).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from hetero_il_ros.bag_io.topics import SAMPLE_TOPIC

PAIRINGS = ("previous", "nearest")
EPISODE_RULES = ("gap", "topic", "bag")


def _opt(help: str, choices: tuple[str, ...] | None = None, in_manifest: bool = True) -> dict:
    return {"help": help, "choices": choices, "in_manifest": in_manifest}


@dataclass(frozen=True)
class FleetOptions:
    """Where the state and action are in each bag, how they pair, and where episodes begin."""

    state_topic: tuple[str, ...] = field(
        default=(),
        metadata=_opt(
            "topic(s) with the state, each TOPIC or TOPIC:FIELD,FIELD (several are concatenated in order); "
            "none: bags in this project's DemoSample schema"
        ),
    )
    action_topic: str = field(default="", metadata=_opt("topic with the action, TOPIC or TOPIC:FIELD,FIELD"))
    sample_topic: str = field(default=SAMPLE_TOPIC, metadata=_opt("DemoSample topic (bags in our schema)"))
    joint_names: tuple[str, ...] = field(
        default=(), metadata=_opt("JointState joints to use, in this order (default: the first message's)")
    )
    with_velocity: bool = field(default=False, metadata=_opt("JointState state: append the joint velocities"))
    pairing: str = field(
        default="previous",
        metadata=_opt("pair each action with the state before it (what the operator saw) or the nearest", PAIRINGS),
    )
    tolerance_s: float = field(default=0.05, metadata=_opt("largest state-action time difference paired, s"))
    episode_rule: str = field(
        default="gap",
        metadata=_opt(
            "where episodes begin: a gap between state messages, a message on episode_topic, or each bag",
            EPISODE_RULES,
        ),
    )
    episode_gap_factor: float = field(
        default=5.0, metadata=_opt("rule gap: a new episode where states are this many median periods apart")
    )
    episode_gap_s: float = field(
        default=0.0, metadata=_opt("rule gap: a fixed gap in seconds instead (0: from episode_gap_factor)")
    )
    episode_topic: str = field(default="", metadata=_opt("rule topic: every message on it starts an episode"))
    oracle_labels: str = field(
        default="", metadata=_opt("folder of <demonstrator id>.npy ground-truth labels (one bool per sample)")
    )
    allow_outside_paths: bool = field(
        default=False,
        metadata=_opt("let fleet.yaml name bags and labels outside its own folder", in_manifest=False),
    )

    @property
    def generic(self) -> bool:
        """State and action on topics of common message types (not our DemoSample schema)."""
        return bool(self.state_topic or self.action_topic)

    def replace(self, **changes: Any) -> FleetOptions:
        return dataclasses.replace(self, **changes)

    def manifest_entries(self) -> dict[str, Any]:
        """The settings that differ from the defaults, as fleet.yaml keys."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata["in_manifest"] and value != f.default:
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


DEFAULTS = FleetOptions()
FIELDS = {f.name: f for f in dataclasses.fields(FleetOptions)}
MANIFEST_KEYS = tuple(name for name, f in FIELDS.items() if f.metadata["in_manifest"])


def coerce(name: str, value: Any, where: str) -> Any:
    """`value` as field `name` wants it, or ValueError naming `where` and the key."""
    default = FIELDS[name].default
    choices = FIELDS[name].metadata["choices"]
    if isinstance(default, tuple):
        items = [value] if isinstance(value, str) else value
        if not isinstance(items, list) or not all(isinstance(v, str) for v in items):
            raise ValueError(f"{where}: {name} must be a string or a list of strings, got {value!r}")
        return tuple(v for v in items if v)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where}: {name} must be true or false, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise ValueError(f"{where}: {name} must be a number >= 0, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"{where}: {name} must be a string, got {value!r}")
    if choices and value not in choices:
        raise ValueError(f"{where}: {name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def add_fleet_arguments(parser: argparse.ArgumentParser) -> None:
    """`--state-topic`, `--action-topic`, ...: one flag per field; unset flags leave fleet.yaml's values."""
    g = parser.add_argument_group("fleet description (flags override the fleet's fleet.yaml; see README)")
    for name, f in FIELDS.items():
        flag = "--" + name.replace("_", "-")
        default = f.default
        shown = f"{f.metadata['help']} (default {list(default) if isinstance(default, tuple) else default})"
        if isinstance(default, tuple):
            g.add_argument(flag, nargs="+", default=None, metavar="NAME", help=shown)
        elif isinstance(default, bool):
            g.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=shown)
        else:
            g.add_argument(flag, type=type(default), choices=f.metadata["choices"], default=None, help=shown)


def given_in_args(args: argparse.Namespace) -> dict[str, Any]:
    """The fleet settings given on the command line, checked."""
    return {name: coerce(name, v, "command line") for name in FIELDS if (v := getattr(args, name, None)) is not None}


def declare_fleet_parameters(node) -> dict[str, Any]:
    """Declare every field as a ROS parameter of `node`; returns those set to something but the default."""
    from rcl_interfaces.msg import ParameterDescriptor

    given = {}
    for name, f in FIELDS.items():
        default = f.default
        ros_default = (list(default) or [""]) if isinstance(default, tuple) else default
        choices = f.metadata["choices"]
        text = f.metadata["help"] + (f" (one of {' | '.join(choices)})" if choices else "")
        descriptor = ParameterDescriptor(description=text, read_only=True)  # read once, when the node starts
        value = node.declare_parameter(name, ros_default, descriptor).value
        value = coerce(name, list(value) if isinstance(default, tuple) else value, f"parameter {name}")
        if value != default:
            given[name] = value
    return given
