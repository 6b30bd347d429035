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
    from hetero_il_ros.app.settings import stage1_config as _stage1_config
    from hetero_il_ros.cli import build_parser

    flags = ["--pool", "episode", "--pool-steps", "3", "--restarts", "2"]
    config = _stage1_config(build_parser().parse_args(["score", "--fleet", "f", *flags]))
    assert (config.pool, config.pool_steps, config.restarts) == ("episode", 3, 2)
    with pytest.raises(ValueError, match="pool_steps"):
        _stage1_config(build_parser().parse_args(["score", "--fleet", "f", "--pool-steps", "0"]))


SCORE_FAST = ["score", "--synthetic", "general", "--restarts", "2", "--epochs", "10", "--lr", "1e-3"]


def test_an_untrusted_result_is_written_marked_and_exits_3_unless_accepted(tmp_path, capsys):
    import json

    from hetero_il_ros.cli import EXIT_UNTRUSTED
    from hetero_il_ros.core.trust import MIN_SAMPLES

    few = [*SCORE_FAST, "--samples", str(MIN_SAMPLES - 50)]
    assert main([*few, "--out", str(tmp_path / "run")]) == EXIT_UNTRUSTED == 3
    table = capsys.readouterr().out.strip().splitlines()
    assert table[0].split()[-2:] == ["90%", "interval"]
    assert table[-1].startswith("UNTRUSTED: ") and f"'demo_0' has only {MIN_SAMPLES - 50} samples" in table[-1]
    trust = json.loads((tmp_path / "run" / "trust.json").read_text())
    written = json.loads((tmp_path / "run" / "expertise.json").read_text())
    assert written["trusted"] is False  # the verdict beside α̂, as in trust.json
    expertise = written["alpha"]
    assert trust["trusted"] is False and trust["level"] == 0.9
    assert trust["model"] in ("paper", "consensus", "mixture")  # mixture: the expert chose it for some operator
    assert f"'demo_5' has only {MIN_SAMPLES - 50} samples (fewer than {MIN_SAMPLES})" in trust["reasons"]
    assert trust["intervals"].keys() == expertise.keys()
    for demo_id, (low, high) in trust["intervals"].items():
        assert 0.0 <= low <= expertise[demo_id] <= high <= 1.0
    assert main([*few, "--accept-untrusted"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("UNTRUSTED: ")


def test_a_trusted_result_exits_0_and_says_so(tmp_path, capsys):
    import json

    from hetero_il_ros.core.precision import resolve_precision

    assert main([*SCORE_FAST, "--samples", "800", "--out", str(tmp_path / "run")]) == 0
    captured = capsys.readouterr()
    out = captured.out.strip().splitlines()
    assert out[-1] == "TRUSTED"
    # auto says which model it kept and why, and the run in which arithmetic f was trained
    assert out[-2].startswith("model choice: the paper's model gains ") and "held-out samples" in out[-2]
    assert out[-3].endswith(f" s ({resolve_precision('auto')} training)")
    # off a terminal the bar is drawn at its start and end, not once per epoch (54 times before progress.py)
    assert 1 <= captured.err.count("Stage 1:") <= 4
    trust = json.loads((tmp_path / "run" / "trust.json").read_text())
    assert trust["trusted"] is True and trust["reasons"] == []
    assert all(high - low < 0.3 for low, high in trust["intervals"].values())
