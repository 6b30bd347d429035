"""Simulated fleets in MuJoCo: shipped demonstrators, the recorder's bags, and Stage 1 on them."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.record import GROUND_TRUTH, record_fleet
from hetero_il_ros.bag_io.writer import BagExistsError
from hetero_il_ros.cli import main as cli
from hetero_il_ros.core.alignment import GroundTruthOracle
from hetero_il_ros.core.demonstrators import DemonstratorPolicy, evaluate
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.fleet_sim import DRAW_POOL, draw, mixture_demonstrator, operator_kinds, rollouts
from hetero_il_ros.core.operators import OPERATOR_KINDS, LaggedPolicy, load_calibration

POLICIES = Path(__file__).resolve().parents[1] / "bags" / "policies" / "Hopper-v5"
DEFAULT_FLEET = Path(__file__).resolve().parents[1] / "bags" / "default_fleet"


@pytest.fixture(scope="module")
def policies():
    return DemonstratorPolicy.load(POLICIES / "optimal.safetensors"), DemonstratorPolicy.load(
        POLICIES / "suboptimal.safetensors"
    )


@pytest.mark.parametrize("name", ["optimal", "suboptimal"])
@pytest.mark.parametrize("task", ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Swimmer-v5"])
def test_shipped_checkpoints_reach_their_tabulated_return(task, name):
    folder = POLICIES.parent / task
    policy = DemonstratorPolicy.load(folder / f"{name}.safetensors")
    table = json.loads((folder / "selection.json").read_text())[name]
    returns = evaluate(policy, task, episodes=3, seed=50_000)  # the seeds of the table, first 3
    assert abs(returns.mean() - table["reeval_return_mean"]) <= 3 * table["reeval_return_std"] + 0.05 * abs(
        table["reeval_return_mean"]
    )


@pytest.mark.parametrize("task", ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Swimmer-v5"])
def test_suboptimal_is_clearly_worse_but_purposeful(task):
    table = json.loads((POLICIES.parent / task / "selection.json").read_text())
    ratio = table["suboptimal"]["reeval_return_mean"] / table["optimal"]["reeval_return_mean"]
    assert 0.1 <= ratio <= 0.4


def test_recorder_round_trip(tmp_path, policies):
    optimal, sub = policies
    out = record_fleet("Hopper-v5", optimal, [sub, LaggedPolicy(optimal, 3)], [0.2, 0.7], 400, tmp_path / "f", seed=3)
    dataset, recordings, failures = load_fleet(out)
    assert failures == {} and dataset.ids == ["demonstrator_0", "demonstrator_1"]
    truth = load_ground_truth(out, recordings)
    np.testing.assert_allclose(truth.realised_alphas(dataset), [0.2, 0.7])
    # the bags hold exactly what the simulator produced (same seeds -> same trajectories)
    import gymnasium as gym

    rng = np.random.default_rng(3)
    env = gym.make("Hopper-v5")
    traj = mixture_demonstrator(env, optimal, sub, 0.2, 400, rng, seed=3 * 1_000_000)
    np.testing.assert_array_equal(recordings["demonstrator_0"].states, traj.states)
    np.testing.assert_array_equal(recordings["demonstrator_0"].actions, traj.actions)
    np.testing.assert_array_equal(truth.aligned(dataset)[0], traj.optimal)
    np.testing.assert_array_equal(dataset.demonstrations[0].episodes, traj.episodes)
    # labels live only in ground_truth.yaml and the evaluation topic, never in the manifest
    manifest = yaml.safe_load((out / "fleet.yaml").read_text())
    assert "alpha" not in json.dumps(manifest) and (out / GROUND_TRUTH).is_file()
    with pytest.raises(BagExistsError):
        record_fleet("Hopper-v5", optimal, [sub], [0.5, 0.6], 10, out)


def test_drawn_pairs_come_from_many_rollouts_and_keep_their_episode_and_step(policies):
    import gymnasium as gym

    optimal, sub = policies
    env = gym.make("Hopper-v5")
    n, alpha = 400, 0.5
    whole = mixture_demonstrator(env, optimal, sub, alpha, n, np.random.default_rng(0), seed=9)
    drawn = mixture_demonstrator(env, optimal, sub, alpha, n, np.random.default_rng(0), seed=9, mode="drawn")
    assert len(drawn.states) == n and drawn.optimal.sum() == whole.optimal.sum() == round(alpha * n)
    # π*'s 200 pairs: one episode whole, several when drawn from 10x as many steps
    assert len(np.unique(whole.episodes[whole.optimal])) == 1
    assert len(np.unique(drawn.episodes[drawn.optimal])) > 1
    source = rollouts(env, optimal, DRAW_POOL * 200, np.random.default_rng(5), False, seed=9)
    picked = draw(source, 200, np.random.default_rng(5))
    assert sum(len(e["states"]) for e in picked) == 200
    by_return = {e["return"]: e for e in source}
    for e in picked:  # each drawn pair is its source episode's own row at the recorded step
        assert np.all(np.diff(e["steps"].astype(int)) > 0)
        np.testing.assert_array_equal(e["states"], by_return[e["return"]]["states"][e["steps"]])


def test_recorded_mini_fleet_scored_end_to_end(tmp_path, policies):
    optimal, sub = policies
    alphas = [0.1, 0.5, 0.9]
    out = record_fleet("Hopper-v5", optimal, [sub], alphas, 1500, tmp_path / "f", seed=1)
    dataset, recordings, _ = load_fleet(out)
    truth = load_ground_truth(out, recordings)
    cfg = Stage1Config(lr=1e-3, batch_size=500, epochs=20, restarts=2)
    res = fit_stage1(dataset, cfg, query=GroundTruthOracle(dataset, truth))
    # per sample (pool="sample") 0.018 was measured here: episodes of both start from the same
    # reset states, and the hard E-step counts that overlap against π*. Pooled over episodes (the
    # default): 0.0 measured
    assert res.pooled
    assert np.abs(res.alpha - np.array(alphas)).mean() < 0.005


def test_cli_record_then_score(tmp_path, capsys):
    assert (
        cli(
            [
                "record",
                "--policies",
                str(POLICIES),
                "--alphas",
                "0.2,0.8",
                "--samples",
                "600",
                "--suboptimal",
                "per-operator",
                "--out",
                str(tmp_path / "f"),
            ]
        )
        == 0
    )
    # the truth names each operator's failure, as the recorder dealt them
    truth = yaml.safe_load((tmp_path / "f" / GROUND_TRUTH).read_text())["demonstrators"]
    calibration = load_calibration(POLICIES)
    kinds = [truth[f"demonstrator_{i}"]["suboptimal_kind"] for i in range(2)]
    assert kinds == operator_kinds(2, 0, calibration) and set(kinds) <= set(OPERATOR_KINDS)
    assert (
        cli(
            [
                "score",
                "--fleet",
                str(tmp_path / "f"),
                "--restarts",
                "1",
                "--epochs",
                "10",
                "--lr",
                "1e-3",
                "--out",
                str(tmp_path / "run"),
                "--accept-untrusted",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "demonstrator_0" in out and "alpha_true" in out
    expertise = json.loads((tmp_path / "run" / "expertise.json").read_text())
    assert expertise["alpha"].keys() == {"demonstrator_0", "demonstrator_1"}
    assert cli(["score", "--fleet", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.skipif(not DEFAULT_FLEET.is_dir(), reason="default fleet not shipped yet")
def test_shipped_default_fleet_is_complete():
    dataset, recordings, failures = load_fleet(DEFAULT_FLEET)
    assert failures == {} and len(dataset) == 6 and all(len(r.problems) == 0 for r in recordings.values())
    truth = load_ground_truth(DEFAULT_FLEET, recordings)
    np.testing.assert_allclose(truth.realised_alphas(dataset), np.linspace(0.1, 0.9, 6), atol=1e-3)


def test_lapse_schedule_has_the_asked_stationary_share_and_run_length():
    from hetero_il_ros.core.fleet_sim import lapse_schedule

    good = lapse_schedule(200_000, 0.3, 20.0, np.random.default_rng(0))
    assert abs(good.mean() - 0.3) < 0.01
    edges = np.flatnonzero(np.diff(good.astype(np.int8)))  # last step of every run
    runs = np.diff(edges)
    starts_good = good[edges[:-1] + 1]
    assert abs(runs[starts_good].mean() - 20.0) < 1.0  # good runs
    assert abs(runs[~starts_good].mean() - 20.0 * 0.7 / 0.3) < 3.0  # bad runs: L (1 - a) / a


@pytest.mark.parametrize("task", ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Swimmer-v5"])
def test_every_shipped_bad_operator_is_clearly_worse_than_optimal(task):
    from hetero_il_ros.core.operators import OPERATOR_KINDS, load_calibration, make_operator

    table = load_calibration(POLICIES.parent / task)
    assert all(table["kinds"][k]["ok"] and table["kinds"][k]["ratio"] <= 0.5 for k in OPERATOR_KINDS)
    # one kind re-measured on the table's own seeds: the recorded return is what the operator does
    folder = POLICIES.parent / task
    optimal = DemonstratorPolicy.load(folder / "optimal.safetensors")
    row = table["kinds"]["lag"]
    lagged = make_operator("lag", row["strength"], optimal, None, table["seed"])
    returns = evaluate(lagged, task, episodes=table["episodes"], seed=60_000)
    assert returns.mean() == pytest.approx(row["return"], rel=1e-6, abs=1e-6)
