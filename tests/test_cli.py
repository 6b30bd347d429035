"""The command line's contract: help for every subcommand, exit codes scripts can trust."""

import pytest

from hetero_il_ros.cli import BENCHMARKS, main


@pytest.mark.parametrize("command", ["score", "record", "demo", "export", "report", "pipeline", "benchmark"])
def test_every_subcommand_explains_itself(command, capsys):
    with pytest.raises(SystemExit) as done:
        main([command, "--help"])
    assert done.value.code == 0 and "usage: hetero-il" in capsys.readouterr().out


@pytest.mark.parametrize("name", BENCHMARKS)
def test_benchmarks_are_reachable_from_the_cli(name, capsys):
    assert main(["benchmark", name, "--help"]) == 0
    assert "usage:" in capsys.readouterr().out


def test_bad_arguments_exit_2_with_a_message(capsys):
    with pytest.raises(SystemExit) as done:
        main(["benchmark", "no_such_benchmark"])
    assert done.value.code == 2 and "invalid choice" in capsys.readouterr().err
    assert main(["score", "--fleet", "/nonexistent/fleet"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_stage1_flags_reach_the_fit_configuration():
    from hetero_il_ros.cli import _stage1_config, build_parser

    flags = ["--pool", "episode", "--pool-steps", "3", "--restarts", "2"]
    config = _stage1_config(build_parser().parse_args(["score", "--fleet", "f", *flags]))
    assert (config.pool, config.pool_steps, config.restarts) == ("episode", 3, 2)
    with pytest.raises(ValueError, match="pool_steps"):
        _stage1_config(build_parser().parse_args(["score", "--fleet", "f", "--pool-steps", "0"]))
