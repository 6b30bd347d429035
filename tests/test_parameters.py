"""Each setting declared once: the options, the node parameters and config/*.yaml all come from app/settings.py."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import yaml
from ros_harness import Client, isolate_ros

from hetero_il_ros.pipeline import NodeProcess

isolate_ros()

from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters  # noqa: E402

from hetero_il_ros.app.settings import (  # noqa: E402
    SettingError,
    Stage1Settings,
    add_arguments,
    declared,
    from_args,
    node_settings,
    parameters_yaml,
)
from hetero_il_ros.app.training import TrainerSettings  # noqa: E402
from hetero_il_ros.cli import build_parser  # noqa: E402
from hetero_il_ros.nodes.parameters import descriptor  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


@pytest.mark.parametrize("node", ["scorer", "trainer", "ingest"])
def test_the_parameter_files_are_the_declarations(node):
    assert (CONFIG / f"{node}.yaml").read_text() == parameters_yaml(node, node_settings()[node])


def test_every_stage1_setting_is_an_option_of_score_and_pipeline_and_reaches_its_check():
    for command in (["score", "--fleet", "f"], ["pipeline", "--fleet", "f"]):
        args = build_parser().parse_args([*command, "--min-heldout-t", "0.5", "--dispersion-eps", "1e-5"])
        config = from_args(Stage1Settings, args).config()
        assert (config.min_heldout_t, config.dispersion_eps) == (0.5, 1e-5)
        args = build_parser().parse_args([*command, "--restarts", "0"])
        with pytest.raises(SettingError, match="--restarts: restarts must be >= 1, got 0"):
            from_args(Stage1Settings, args)


def test_the_pipeline_passes_every_stage1_option_on_to_the_scorer():
    from hetero_il_ros.pipeline import node_parameters

    args = build_parser().parse_args(["pipeline", "--fleet", "f", "--pool-steps", "4", "--holdout", "0.2"])
    args.env_id = "Hopper-v5"
    params = node_parameters(args)["scorer"]
    assert (params["pool_steps"], params["holdout"]) == (4, 0.2)
    assert set(params) == {f for f in Stage1Settings.__dataclass_fields__}


def test_a_choice_outside_the_declared_ones_is_a_usage_error():
    parser = argparse.ArgumentParser()
    add_arguments(parser, Stage1Settings, ("model",))
    with pytest.raises(SettingError, match="model must be one of paper | components | consensus | mixture | auto"):
        from_args(Stage1Settings, parser.parse_args(["--model", "best"]))


def test_a_rule_no_range_states_is_stated_in_the_help_and_the_parameter_description():
    parser = argparse.ArgumentParser()
    add_arguments(parser, TrainerSettings, ("env_id",))
    assert "(a task gymnasium has registered, such as Hopper-v5)" in " ".join(parser.format_help().split())
    env_id = next(d for d in declared(TrainerSettings) if d.name == "env_id")
    assert descriptor(env_id).additional_constraints == "a task gymnasium has registered, such as Hopper-v5"
    with pytest.raises(SettingError, match="env_id 'Hoper-v5' is not a registered gymnasium task"):
        from_args(TrainerSettings, parser.parse_args(["--env", "Hoper-v5"]))


def parameter(name: str, value: int) -> Parameter:
    return Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value))


def test_a_node_takes_its_params_file_and_declares_ranges_choices_and_read_only(tmp_path, client):
    doc = yaml.safe_load((CONFIG / "scorer.yaml").read_text())
    doc["/**"]["ros__parameters"].update(restarts=3, model="paper", output_dir=str(tmp_path / "out"))
    params_file = tmp_path / "scorer.yaml"
    params_file.write_text(yaml.safe_dump(doc))
    before = params_file.read_bytes()
    scorer = NodeProcess("scorer", {}, tmp_path, params_file=params_file)
    try:
        got = client.call(GetParameters, "/scorer/get_parameters", GetParameters.Request(names=["restarts", "model"]))
        assert [v.integer_value for v in got.values[:1]] + [got.values[1].string_value] == [3, "paper"]
        described = client.call(
            DescribeParameters, "/scorer/describe_parameters", DescribeParameters.Request(names=["restarts", "model"])
        ).descriptors
        restarts, model = described
        assert restarts.read_only and restarts.integer_range[0].from_value == 1
        assert "one of paper | components | consensus | mixture | auto" in model.description and model.read_only
        assert model.additional_constraints == "one of paper | components | consensus | mixture | auto"
        assert restarts.additional_constraints == ""  # its range says it
        refused = client.call(
            SetParameters, "/scorer/set_parameters", SetParameters.Request(parameters=[parameter("restarts", 0)])
        ).results[0]
        assert not refused.successful and "read-only" in refused.reason
        client.spin_until(lambda: "waiting for the fleet (chunks on /fleet/demonstrations)" in scorer.output())
    finally:
        assert scorer.stop() == 0, scorer.tail()
    assert params_file.read_bytes() == before


def test_a_value_out_of_range_stops_the_node_with_the_parameter_and_its_range(tmp_path):
    scorer = NodeProcess("scorer", {"restarts": 0, "output_dir": tmp_path / "out"}, tmp_path)
    assert scorer.wait(60) == 1  # EXIT_FAILED, as for any node failure
    assert "error: node /scorer restarts:" in scorer.output() and "must be >= 1" in scorer.output()
    assert "Traceback" not in scorer.output()


def test_a_task_gymnasium_does_not_have_stops_the_trainer_before_it_waits_for_stage1(tmp_path):
    trainer = NodeProcess("trainer", {"env_id": "Hopper-v9", "checkpoint_dir": tmp_path / "out"}, tmp_path)
    assert trainer.wait(60) == 1
    assert "error: node /trainer: env_id 'Hopper-v9' is not a registered gymnasium task" in trainer.output()
    assert "It provides versioned environments" in trainer.output()  # gymnasium's own hint, passed on
    assert "Traceback" not in trainer.output() and not (tmp_path / "out").exists()
