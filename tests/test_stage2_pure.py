"""Stage 2 building blocks that need no simulator: selection, early stop, reward, losses, config, checkpoints."""

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage2 import METHODS, SACConfig, Stage2Config
from hetero_il_ros.core.stage2.checkpoint import latest_checkpoint, write_checkpoint
from hetero_il_ros.core.stage2.refinement import (
    agent_penalty,
    mixup_loss,
    positive_loss,
    sample_indices,
    wgail_weights,
)
from hetero_il_ros.core.stage2.reward import LogScoreReward, log_score
from hetero_il_ros.core.stage2.selection import (
    RelabelState,
    initial_d_opt,
    next_relabel_state,
    set_changes,
    top_k_indices,
)


def test_top_k_keeps_the_highest_scores_with_ties_to_the_lower_index():
    scores = np.array([0.1, 0.9, 0.5, 0.9, 0.3])
    np.testing.assert_array_equal(top_k_indices(scores, 0.4), [1, 3])
    np.testing.assert_array_equal(top_k_indices(scores, 0.6), [1, 2, 3])
    np.testing.assert_array_equal(top_k_indices(np.full(3, 0.5), 0.34), [0])
    assert len(top_k_indices(np.zeros(5), 0.19)) == 0  # ⌊0.95⌋ = 0
    assert len(top_k_indices(np.random.default_rng(0).random(100), 0.29)) == 29  # 0.29 * 100 < 29 in floating point


def test_initial_d_opt_is_f_strictly_above_half():
    np.testing.assert_array_equal(initial_d_opt(np.array([0.5, 0.51, 0.2, 0.99])), [1, 3])


def test_changes_count_removed_and_added_samples():
    assert set_changes(np.array([1, 2, 3]), np.array([2, 3, 4])) == 2
    assert set_changes(np.array([1, 2]), np.array([1, 2])) == 0
    assert set_changes(np.array([], int), np.array([7, 8, 9])) == 3


def test_early_stop_freezes_after_patience_consecutive_small_changes():
    changes = [100, 20, 10, 40, 5, 29, 0, 1000, 0]
    state, streaks, frozen = RelabelState(), [], []
    for c in changes:
        state = next_relabel_state(state, c, delta=30, patience=3)
        streaks.append(state.streak)
        frozen.append(state.frozen)
    assert streaks == [0, 1, 2, 0, 1, 2, 3, 3, 3]  # 40 breaks the run; 29 < 30 continues one
    assert frozen == [False] * 6 + [True] * 3  # frozen is final: the 1000 after it changes nothing
    assert next_relabel_state(RelabelState(), 30, delta=30, patience=1) == RelabelState(0, False)  # Δ_t < δ, strictly


def test_table13_defaults():
    cfg = Stage2Config()
    assert (cfg.delta, cfg.patience, cfg.f_lr, cfg.f_batch) == (30, 5, 1e-4, 1024)


def _model_with_bias(bias: float) -> ScoringModel:
    model = ScoringModel(3, 2, (8,))
    with torch.no_grad():
        model.net[-1].weight.zero_()
        model.net[-1].bias.fill_(bias)
    return model.eval()


def test_log_score_is_log_f_and_finite_where_f_is_exactly_zero():
    states, actions = np.zeros((4, 3)), np.zeros((4, 2))
    assert np.all(_model_with_bias(-1e4).score(np.zeros((4, 5))) == 0.0)  # sigmoid underflows to exactly 0
    log_f = math.log(1 / (1 + math.exp(-0.7)))
    unshifted = log_score(_model_with_bias(-1e4), states, actions, shift=False)
    np.testing.assert_array_equal(unshifted, np.float32(math.log(1e-6)))
    np.testing.assert_allclose(log_score(_model_with_bias(0.7), states, actions, shift=False), log_f)
    # the default shifts by -log(floor): the same differences between actions, never negative
    np.testing.assert_array_equal(log_score(_model_with_bias(-1e4), states, actions), np.float32(0.0))
    np.testing.assert_allclose(log_score(_model_with_bias(0.7), states, actions), log_f - math.log(1e-6), rtol=1e-6)


def test_wrapper_returns_log_f_and_hides_the_true_reward_in_info():
    model = _model_with_bias(-1e4)  # f = 0 everywhere: the worst case for log f
    seen = []

    def reward_fn(s, a):
        seen.append((s.copy(), a.copy()))
        return log_score(model, s[:, :3], a[:, :2], shift=False)

    env = LogScoreReward(gym.make("Hopper-v5"), reward_fn)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        action = env.action_space.sample()
        next_obs, reward, _, _, info = env.step(action)
        assert np.isfinite(reward) and reward == pytest.approx(math.log(1e-6))
        assert info["true_reward"] != reward  # the env's own reward is there, only for evaluation
        np.testing.assert_array_equal(seen[-1][0][0], obs)  # scored on the state the action was taken in
        np.testing.assert_array_equal(seen[-1][1][0], action)
        obs = next_obs


def test_mixup_endpoints_are_the_two_plain_terms():
    torch.manual_seed(0)
    model = ScoringModel(3, 2, (16,)).eval()
    pos, agent = torch.randn(64, 5), torch.randn(64, 5)
    ones, zeros = torch.ones(64), torch.zeros(64)
    torch.testing.assert_close(mixup_loss(model, pos, agent, ones), positive_loss(model, pos))
    torch.testing.assert_close(mixup_loss(model, pos, agent, zeros), agent_penalty(model, agent))
    torch.testing.assert_close(agent_penalty(model, agent), -torch.log(1 - model(agent)).mean())


def test_wgail_weights_are_the_odds_ratio_times_pi_to_the_power():
    f = np.array([0.5, 0.8, 0.2])
    logit = np.log(f / (1 - f))
    np.testing.assert_allclose(wgail_weights(logit, np.zeros(3), beta=0.0), (f / (1 - f)) / (f / (1 - f)).mean())
    w = wgail_weights(logit, np.log([1.0, 2.0, 4.0]), beta=1.0)
    expected = np.sqrt(f / (1 - f) * [1.0, 2.0, 4.0])
    np.testing.assert_allclose(w, expected / expected.mean())


def test_weighted_sampling_never_draws_a_zero_weight():
    pool, rng = np.array([10, 20, 30]), np.random.default_rng(0)
    draws = sample_indices(pool, np.array([1.0, 0.0, 3.0]), 10_000, rng)
    assert set(np.unique(draws)) == {10, 30}
    assert 0.7 < (draws == 30).mean() < 0.8


def test_oracle_methods_are_named_so_and_configs_round_trip():
    for name, cfg in METHODS.items():
        assert cfg.uses_ground_truth == name.endswith("_oracle"), name
        assert Stage2Config.from_dict(cfg.to_dict()) == cfg
    assert METHODS["scoring"] == Stage2Config()
    for bad in (
        {"demos": "d_opt", "reward_model": "gail"},
        {"demo_weights": "wgail"},
        {"top_k": 0.0},
        {"reward_model": "sac"},
    ):
        with pytest.raises(ValueError):
            dataclasses.replace(Stage2Config(), **bad)
    with pytest.raises(ValueError):
        SACConfig(net_arch=(64, 64, 64))
    with pytest.raises(ValueError, match="n_critics must be at least 2"):
        SACConfig(n_critics=1)
    assert SACConfig(n_critics=5).kwargs()["policy_kwargs"] == {"net_arch": [256, 256], "n_critics": 5}
    assert (
        Stage2Config.from_dict(dataclasses.replace(Stage2Config(), sac=SACConfig(n_critics=5)).to_dict()).sac.n_critics
        == 5
    )


def test_a_failed_checkpoint_leaves_the_previous_one_in_place(tmp_path):
    write_checkpoint(tmp_path, "iter_0001", lambda d: (d / "x").write_text("one"))

    def broken(d):
        (d / "x").write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError):
        write_checkpoint(tmp_path, "iter_0002", broken)
    assert latest_checkpoint(tmp_path).name == "iter_0001"
    assert (latest_checkpoint(tmp_path) / "x").read_text() == "one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["iter_0001", "latest"]  # no temporary left behind
    write_checkpoint(tmp_path, "iter_0002", lambda d: (d / "x").write_text("two"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["iter_0002", "latest"]  # the old one is pruned
