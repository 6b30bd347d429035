"""Each setting declared once: a dataclass field with its help, its constraint and whether it is read once.

From the declaration `add_arguments` makes the `hetero-il` options and `nodes/parameters.py` the ROS
parameter declarations (ranges, choices, read-only), so the CLI, the nodes and the pipeline cannot
drift apart. A face may give an option another default (the pipeline runs a short Stage 2 by
default) but never another meaning, name or check. The config/*.yaml parameter files are written
from these declarations (`python -m hetero_il_ros.app.settings config`), and a test keeps them so.
No torch and no ROS are imported here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hetero_il_ros.app.contracts import EXIT_OK, EXIT_UNTRUSTED
from hetero_il_ros.core.alignment import MAX_QUERY_SAMPLES
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.pooling import POOLS
from hetero_il_ros.core.precision import PRECISIONS
from hetero_il_ros.core.stage1_config import E_STEPS, MODELS, Stage1Config


class SettingError(ValueError):
    """A value breaks its setting's constraint; the message names the setting, where it came from, what is allowed."""


@dataclass(frozen=True)
class Rule:
    """A constraint no range or choice list states: its words, which help texts and parameter
    descriptions show beside the setting as they show a range, and its test of a value ('' for a good
    one, else why not), so what a face says is allowed and what it refuses come from one place."""

    words: str
    test: Callable[[Any], str]


def setting(
    default: Any,
    help: str,
    *,
    low: float | None = None,
    high: float | None = None,
    choices: tuple[str, ...] | None = None,
    read_once: bool = True,
    flag: str | None = None,
    valid: Rule | None = None,
) -> Any:
    """A dataclass field carrying its declaration; `flag` when the option is not `--<name with dashes>`;
    `valid` for a constraint no range or choice list states."""
    meta = {"help": help, "low": low, "high": high, "choices": choices, "read_once": read_once, "flag": flag}
    return field(default=default, metadata={**meta, "valid": valid})


@dataclass(frozen=True)
class Declared:
    """One setting as its declaration says: what faces bind and check."""

    name: str
    default: Any
    help: str
    low: float | None
    high: float | None
    choices: tuple[str, ...] | None
    read_once: bool
    flag: str
    valid: Rule | None = None

    def constraint(self) -> str:
        """The constraint in words ('' for none), for help texts and parameter descriptions."""
        return "; ".join(words for words in (self.range(), self.listed()) if words)

    def range(self) -> str:
        """The bounds in words ('' for none): what a ROS parameter range states by itself."""
        if self.low is not None and self.high is not None:
            return f"{self.low:g} to {self.high:g}"
        if self.low is not None:
            return f">= {self.low:g}"
        return f"<= {self.high:g}" if self.high is not None else ""

    def listed(self) -> str:
        """The choices and the rule in words ('' for neither): what a range cannot state."""
        choices = "one of " + " | ".join(self.choices) if self.choices else ""
        return "; ".join(words for words in (choices, self.valid.words if self.valid else "") if words)

    def describe(self) -> str:
        constraint = self.constraint()
        return f"{self.help} ({constraint})" if constraint else self.help

    def check(self, value: Any, where: str) -> Any:
        """`value` if it keeps the constraint, else SettingError naming `where`."""
        bad = (self.choices and value not in self.choices) or (
            isinstance(value, (int, float))
            and not isinstance(value, bool)
            and ((self.low is not None and value < self.low) or (self.high is not None and value > self.high))
        )
        if bad:
            raise SettingError(f"{where}: {self.name} must be {self.constraint()}, got {value!r}")
        if self.valid is not None and (why := self.valid.test(value)):
            raise SettingError(f"{where}: {self.name} {value!r} {why}")
        return value


def unregistered_task(env_id: str) -> str:
    """'' when gymnasium has the task `env_id`, else why not (its own hint included): the trainer first
    makes its env after Stage 1, minutes into a run, so a misspelt task is refused where it is set."""
    import gymnasium as gym

    try:
        gym.spec(env_id)
    except gym.error.Error as err:
        return f"is not a registered gymnasium task: {err}"
    return ""


REGISTERED_TASK = Rule("a task gymnasium has registered, such as Hopper-v5", unregistered_task)


def declared(cls: type) -> list[Declared]:
    """The declarations of a settings dataclass, in field order."""
    return [
        Declared(
            f.name,
            f.default,
            f.metadata["help"],
            f.metadata["low"],
            f.metadata["high"],
            f.metadata["choices"],
            f.metadata["read_once"],
            f.metadata["flag"] or "--" + f.name.replace("_", "-"),
            f.metadata["valid"],
        )
        for f in dataclasses.fields(cls)
    ]


def add_arguments(group, cls: type, names: tuple[str, ...] | None = None, defaults: dict | None = None) -> None:
    """One option per declared setting (or those in `names`), its dest the setting's name."""
    defaults = defaults or {}
    for d in declared(cls):
        if names is not None and d.name not in names:
            continue
        default = defaults.get(d.name, d.default)
        text = d.describe() if default is None else f"{d.describe()} (default %(default)s)"  # None: the face's own
        if isinstance(d.default, bool):
            group.add_argument(d.flag, dest=d.name, action=argparse.BooleanOptionalAction, default=default, help=text)
        elif isinstance(d.default, tuple):
            group.add_argument(d.flag, dest=d.name, nargs="+", default=list(default), metavar="NAME", help=text)
        else:
            group.add_argument(d.flag, dest=d.name, type=type(d.default), default=default, help=text)


def from_args(cls: type, args: argparse.Namespace):
    """The settings the options of `add_arguments` gave, checked (SettingError names the option); settings
    without an option keep their default."""
    given = options_given(cls, args)
    checked = {d.name: d.check(given[d.name], d.flag) for d in declared(cls) if d.name in given}
    return cls(**{name: tuple(v) if isinstance(v, list) else v for name, v in checked.items()})  # nargs: a list


def options_given(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """The settings of `cls` that have options, as given, unchecked: for a node, which checks them itself."""
    return {d.name: getattr(args, d.name) for d in declared(cls) if hasattr(args, d.name)}


def stage1_config(args: argparse.Namespace) -> Stage1Config:
    """The Stage 1 configuration the options give; SettingError (a ValueError) naming a bad one."""
    return from_args(Stage1Settings, args).config()


def as_parameters(settings) -> dict[str, Any]:
    """Every setting of `settings` by name, as a node takes them (`-p name:=value`, a params file)."""
    return {d.name: getattr(settings, d.name) for d in declared(type(settings))}


def torch_threads() -> Any:
    return setting(1, "torch threads for training", low=1, flag="--threads")


def training_precision_setting(default: str, what: str) -> Any:
    """The arithmetic of `what`'s training steps, one declaration for Stage 1 and the trainer."""
    return setting(
        default,
        f"arithmetic of {what}'s training steps: auto (bfloat16 where the CPU computes it natively, else "
        "float32), float32, or bfloat16; scoring is float32 always",
        choices=PRECISIONS,
    )


def fleet_location() -> Any:
    return setting(
        "",
        "fleet location: a folder with one bag (or sub-folder) per demonstrator, or a fleet.yaml manifest; "
        "the fleet settings (state_topic, ...) override the manifest's",
    )


_S1 = Stage1Config()


@dataclass(frozen=True)
class Stage1Settings:
    """What a user may set of Stage 1 (core/stage1_config.py holds the defaults and the checks between fields)."""

    model: str = setting(
        _S1.model,
        "auto: the paper's one shared suboptimal policy where it fits the fleet, else consensus (pi* is what every "
        "operator shares), or mixture where skill switches inside episodes; paper; consensus; mixture (pi* "
        "shared, judged by the action in each state, skill switching inside episodes: for operators who lapse); "
        "components",
        choices=MODELS,
    )
    e_step: str = setting(_S1.e_step, "expertise update rule", choices=E_STEPS)
    pool: str = setting(_S1.pool, "label each sample alone (the paper) or pool f over its episode", choices=POOLS)
    pool_steps: int = setting(_S1.pool_steps, "with pool episode: how many final E-steps pool", low=1)
    restarts: int = setting(_S1.restarts, "random EM restarts R", low=1)
    epochs: int = setting(_S1.epochs, "M-step epochs per restart", low=1)
    lr: float = setting(_S1.lr, "Adam learning rate of f", low=0.0)
    batch_size: int = setting(_S1.batch_size, "minibatch size", low=1)
    n_queries: int = setting(_S1.n_queries, "alignment queries asked of the expert", low=0, flag="--queries")
    label_checks: int = setting(
        _S1.label_checks,
        "with each alignment query, samples drawn at random from each label for the expert to check (the labels' "
        "precision: too few confirmed optimal marks the result untrusted)",
        low=0,
        high=MAX_QUERY_SAMPLES,
    )
    seed: int = setting(_S1.seed, "random seed", low=0)
    device: str = setting(_S1.device, "torch device: cpu, or cuda where present")
    precision: str = training_precision_setting(_S1.precision, "f")
    holdout: float = setting(
        _S1.holdout, "fraction of each demonstrator held out to test that f predicts", low=0.0, high=0.49
    )
    min_heldout_t: float = setting(
        _S1.min_heldout_t, "a restart must beat the priors on held-out data by this many standard errors", low=0.0
    )
    dispersion_eps: float = setting(_S1.dispersion_eps, "a restart is kept only if Var(alpha) exceeds this", low=0.0)

    def config(self) -> Stage1Config:
        return Stage1Config(**dataclasses.asdict(self))


@dataclass(frozen=True)
class ScorerSettings:
    """The scorer node's own settings, besides Stage 1's."""

    output_dir: str = setting("scorer_output", "folder for the model, scores and the restart cache (resume)")
    expected_demonstrators: int = setting(
        0, "start once this many demonstrators are complete (0: when chunks stop coming)", low=0
    )
    settle_s: float = setting(3.0, "with expected_demonstrators 0: quiet time before starting, s", low=0.0)
    wait_for_verdict: bool = setting(True, "hold the expertise until an expert verdict arrives (or the timeout)")
    verdict_timeout_s: float = setting(120.0, "longest wait for a verdict, s", low=0.0, flag="--verdict-timeout")
    score_chunk_size: int = setting(10_000, "scores per published ScoreChunk", low=1)
    min_samples: int = setting(20, "skip (with a warning) a demonstrator with fewer usable samples than this", low=1)
    query_ttl_s: float = setting(600.0, "an unanswered alignment query expires after this, s", low=0.0)
    max_open_queries: int = setting(8, "unanswered queries kept at once; a new one drops the oldest", low=1)
    torch_threads: int = torch_threads()
    fleet: str = fleet_location()  # empty: the fleet arrives on fleet/demonstrations from ingest nodes


VIEWERS = ("none", "rerun")  # live views of a fit (viewer.py)


@dataclass(frozen=True)
class ViewerSettings:
    """The live view of a fit (viewer.py), for `hetero-il score` and the scorer node."""

    viewer: str = setting(
        "none", "live view of the fit: a Rerun .rrd recording (open it with `rerun FILE`)", choices=VIEWERS
    )
    viewer_out: str = setting("", "the recording's path, ending in .rrd (default: stage1.rrd in the output folder)")
    viewer_url: str = setting(
        "",
        "also stream the recording while it is made to a running viewer at this gRPC address, "
        "e.g. rerun+http://127.0.0.1:9876/proxy (what a plain `rerun` listens on)",
    )


@dataclass(frozen=True)
class IngestSettings:
    fleet: str = fleet_location()
    source_id: str = setting("", "name stamped on every chunk, to tell ingest nodes apart (empty: the node's name)")
    chunk_size: int = setting(10_000, "samples per published chunk: bounds memory per message", low=1)
    demonstrators: tuple[str, ...] = setting(("",), "ingest only these demonstrator ids (empty: all)")


@dataclass(frozen=True)
class OracleSettings:
    fleet: str = fleet_location()
    n: int = setting(0, "samples to ask for (0: the scorer's default)", low=0, high=MAX_QUERY_SAMPLES)


def add_stage1_arguments(parser: argparse.ArgumentParser) -> None:
    """Every Stage 1 setting as an option of `parser` (hetero-il score and pipeline)."""
    add_arguments(parser.add_argument_group("Stage 1 (defaults: the paper's Table 13, except --pool)"), Stage1Settings)


def add_accept_untrusted(parser: argparse.ArgumentParser) -> None:
    """--accept-untrusted, of every command whose exit code says whether the Stage 1 result is trusted."""
    parser.add_argument(
        "--accept-untrusted",
        action="store_true",
        help=f"exit {EXIT_OK}, not {EXIT_UNTRUSTED}, when the Stage 1 result fails a trust check "
        "(it is written and marked untrusted either way)",
    )


def parameters_yaml(node: str, classes: tuple[type, ...]) -> str:
    """A `--params-file` for `node` with every declared setting at its default, each with its help."""
    lines = [
        f"# Parameters of the {node} node, at their defaults (written from hetero_il_ros/app/settings.py).",
        f"# Use: ros2 run hetero_il_ros {node} --ros-args --params-file {node}.yaml",
        "/**:",
        "  ros__parameters:",
    ]
    for cls in classes:
        for d in declared(cls):
            lines.append(f"    # {d.describe()}")
            lines.append(f"    {d.name}: {_yaml(d.default)}")
    return "\n".join(lines) + "\n"


def _yaml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "[" + ", ".join(_yaml(v) for v in value) + "]"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ".nan"
    return str(value)


def node_settings() -> dict[str, tuple[type, ...]]:
    """The settings classes of each node that has a parameter file in config/."""
    from hetero_il_ros.app.training import TrainerSettings  # imports the Stage 2 core (torch)

    return {
        "scorer": (ScorerSettings, Stage1Settings, ViewerSettings),
        "trainer": (TrainerSettings,),
        "ingest": (IngestSettings,),
    }


def main(argv: list[str]) -> int:
    """Write config/<node>.yaml for every node into the folder given."""
    out = Path(argv[0]) if argv else Path("config")
    out.mkdir(exist_ok=True)
    for node, classes in node_settings().items():
        atomic_write_text(out / f"{node}.yaml", parameters_yaml(node, classes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
