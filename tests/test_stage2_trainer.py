"""The Stage 2 trainer on Hopper-v5 with tiny budgets: a fleet recorded from the shipped demonstrators."""

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.demonstrators import DemonstratorPolicy, evaluate
from hetero_il_ros.core.em import Stage1Config, train_scoring_model
from hetero_il_ros.core.errors import FleetError
from hetero_il_ros.core.fleet_sim import mixture_demonstrator
from hetero_il_ros.core.pooling import pool_scores
from hetero_il_ros.core.stage2 import METHODS, SACConfig, Stage2Config, Stage2Trainer
from hetero_il_ros.core.stage2.actor import StandardisedStates, scaled_actions
from hetero_il_ros.core.stage2.demo_replay import successor_rows, terminated_rows
from hetero_il_ros.core.stage2.reward import buffer_transitions, log_score
from hetero_il_ros.core.stage2.trainer import EVAL_SEED

POLICIES = Path(__file__).resolve().parents[1] / "bags" / "policies" / "Hopper-v5"
ALPHAS = np.array([0.2, 0.8])
# seconds, not minutes: small networks, a few hundred env steps per iteration
TINY = {
    "env_steps": 200,
    "f_steps": 100,
    "f_batch": 128,
    "f_lr": 1e-3,
    "f_hidden": (64, 64),
    "bc_steps": 50,
    "eval_episodes": 1,
    "sac": SACConfig(batch_size=64, buffer_size=2000, learning_starts=100, net_arch=(64, 64)),
}


def tiny(name: str = "scoring", **changes) -> Stage2Config:
    bc_init = {"bc_init_steps": 100} if METHODS[name].bc_init_steps else {}
    return dataclasses.replace(METHODS[name], **{**TINY, **bc_init, **changes})


@pytest.fixture(scope="module")
def fleet():
    """Two demonstrators (α = 0.2, 0.8) of 300 samples from real rollouts, and a Stage 1 f fitted with α known."""
    optimal = DemonstratorPolicy.load(POLICIES / "optimal.safetensors")
    sub = DemonstratorPolicy.load(POLICIES / "suboptimal.safetensors")
    env, rng = gym.make("Hopper-v5"), np.random.default_rng(0)
    arrays, labels, episodes, steps = {}, {}, {}, {}
    for i, alpha in enumerate(ALPHAS):
        traj = mixture_demonstrator(env, optimal, sub, float(alpha), 300, rng, seed=1000 * i)
        arrays[f"demo_{i}"], labels[f"demo_{i}"] = (traj.states, traj.actions), traj.optimal
        episodes[f"demo_{i}"], steps[f"demo_{i}"] = traj.episodes, traj.steps
    dataset = FleetDataset.from_arrays(arrays, episodes=episodes, steps=steps)
    model = train_scoring_model(dataset, ALPHAS, Stage1Config(hidden=(64, 64), lr=1e-3, batch_size=200, epochs=20))
    return dataset, GroundTruth(labels), model


def trainer(fleet, config: Stage2Config, **kwargs) -> Stage2Trainer:
    dataset, truth, model = fleet
    truth = truth if config.uses_ground_truth else None
    return Stage2Trainer("Hopper-v5", dataset, config, model=model, alpha=ALPHAS, truth=truth, **kwargs)


def comparable(record) -> dict:
    """A record without its wall-clock timings."""
    return {k: v for k, v in dataclasses.asdict(record).items() if k != "timing"}


def test_the_learner_trains_on_log_f_never_on_the_true_reward(fleet):
    t = trainer(fleet, tiny())
    t.step()
    states, actions = buffer_transitions(t.sac)
    stored = t.sac.replay_buffer.rewards[: t.sac.replay_buffer.pos, 0]
    np.testing.assert_allclose(stored, log_score(t.f, states, actions), rtol=1e-6)
    # log(max(f, 1e-6)) - log(1e-6) lies in [0, 13.82]: never negative, so falling early never pays
    assert np.all(stored >= 0) and np.all(stored <= -np.log(1e-6) + 1e-4)
    assert t.sac.env.envs[0].unwrapped.spec.id == "Hopper-v5"


def test_refinement_pushes_agent_samples_down_and_keeps_d_opt_up(fleet):
    t = trainer(fleet, tiny())
    first = t.step()
    assert first.f_agent < 0.5 * first.f_agent_before
    assert first.f_positives > first.f_positives_before - 0.05
    for record in [first, t.step(), t.step()]:
        assert record.f_positives > record.f_agent + 0.5
        assert record.d_opt_size == 300  # ⌊k·|D|⌋ with k = mean(α̂) = 0.5


def test_d_opt_takes_whole_episodes_when_pooled_and_is_more_precise(fleet):
    dataset, truth, _ = fleet
    labels = np.concatenate(truth.aligned(dataset))
    episode = np.concatenate([d.episodes + 1000 * i for i, d in enumerate(dataset)])
    pooled, alone = trainer(fleet, tiny()), trainer(fleet, tiny(pool="sample"))
    for t in (pooled, alone):
        t.step()
    inside = np.isin(np.arange(len(labels)), pooled.positives)
    split = [e for e in np.unique(episode) if 0 < inside[episode == e].mean() < 1]
    assert len(split) <= 1, f"top-k may cut one episode at its boundary, not {len(split)}"
    precision = {name: labels[t.positives].mean() for name, t in (("pooled", pooled), ("alone", alone))}
    assert precision["pooled"] > 0.95 and precision["pooled"] >= precision["alone"], precision


def test_d_opt_freezes_by_the_early_stop_rule_and_ablations_behave(fleet):
    small = {"env_steps": 50, "delta": 10**9, "patience": 1}  # every Δ_t counts as small: freeze at once
    records = trainer(fleet, tiny(**small)).run(2)
    assert [(r.stable_streak, r.d_opt_frozen) for r in records] == [(1, True), (1, True)]
    assert records[0].d_opt_changes is not None and records[1].d_opt_changes is None  # frozen: not relabelled
    never = trainer(fleet, tiny("scoring_no_early_stop", **small)).run(2)
    assert [(r.stable_streak, r.d_opt_frozen) for r in never] == [(1, False), (2, False)]  # counted, not acted on
    assert never[1].d_opt_changes is not None
    fixed = trainer(fleet, tiny("scoring_no_relabel", env_steps=50))
    before = fixed.positives.copy()
    fixed.step()
    np.testing.assert_array_equal(fixed.positives, before)  # stays {f > 0.5} of Stage 1
    dataset, _, model = fleet
    f = np.split(model.score(dataset.features()[0]), dataset.offsets()[1:-1])
    pooled = np.concatenate([pool_scores(s, d.episodes, "episode") for s, d in zip(f, dataset, strict=True)])
    np.testing.assert_array_equal(before, np.flatnonzero(pooled > 0.5))  # Stage 1's f, pooled over episodes


@pytest.mark.parametrize("name", ["scoring", "bc_d_opt", "bc_d_opt+actor_average", "scoring_rlpd", "scoring_bc"])
def test_resume_from_a_checkpoint_equals_an_uninterrupted_run(fleet, tmp_path, name):
    method, _, averaged = name.partition("+")
    config = tiny(method, **({"actor_average": 1e-2} if averaged else {}))
    straight = trainer(fleet, config, checkpoint_dir=tmp_path / "a")
    straight.run(2)
    first = trainer(fleet, config, checkpoint_dir=tmp_path / "b")
    first.run(1)
    assert comparable(first.log[0]) == comparable(straight.log[0])  # same seed, same numbers: deterministic
    resumed = Stage2Trainer.resume(tmp_path / "b", fleet[0])
    assert resumed.iteration == 1
    resumed.run(2)
    assert comparable(resumed.log[1]) == comparable(straight.log[1])
    np.testing.assert_array_equal(resumed.positives, straight.positives)
    for a, b in zip(resumed.f.state_dict().values(), straight.f.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(resumed.sac.policy.state_dict().values(), straight.sac.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for key, value in straight.policy().weights.items():  # the averaged actor handed out, too
        np.testing.assert_array_equal(resumed.policy().weights[key], value)
    assert (tmp_path / "b" / "latest").read_text() == "iter_0002"
    assert sorted(p.name for p in (tmp_path / "b" / "policies").iterdir()) == [
        "iter_0001.json",
        "iter_0001.safetensors",
        "iter_0002.json",
        "iter_0002.safetensors",
    ]


@pytest.mark.parametrize("standardise", [True, False])
def test_the_snapshot_plays_what_the_actor_plays(fleet, standardise):
    t = trainer(fleet, tiny("bc_d_opt", standardise_states=standardise, actor_average=0.0))  # the live actor
    t.step()
    extractor = t.sac.actor.features_extractor
    assert isinstance(extractor, StandardisedStates) == standardise
    states = t._split(t.x)[0]
    if standardise:  # D's statistics, fixed
        np.testing.assert_allclose(extractor.mean.numpy(), states.mean(axis=0), rtol=1e-5, atol=1e-5)
        assert t.sac.critic.features_extractor.std.shape == (states.shape[1],)
    obs = states[::37]
    with torch.no_grad():
        played = t.sac.actor(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).numpy()
    snapshot = np.array([t.policy().act(o) for o in obs])
    np.testing.assert_allclose(snapshot, t.sac.policy.unscale_action(played), atol=1e-5)


@pytest.mark.parametrize("name", ["bc_d_opt", "scoring_rlpd_bc"])
def test_the_policy_handed_out_is_the_average_of_the_actors_updates(fleet, name):
    rate = 0.05
    t = trainer(fleet, tiny(name, actor_average=rate))
    live = list(t.sac.actor.parameters())
    expected = [p.detach().clone() for p in live]

    def average(*_):
        with torch.no_grad():
            for e, p in zip(expected, live, strict=True):
                e.mul_(1 - rate).add_(p.detach(), alpha=rate)

    t.sac.actor.optimizer.register_step_post_hook(average)
    record = t.step()
    before = [p.detach().clone() for p in live]
    handed_out = t.policy()
    assert all(torch.equal(a, p) for a, p in zip(before, live, strict=True))  # the live actor is left as it was
    averaged = dict(zip((n for n, _ in t.sac.actor.named_parameters()), expected, strict=True))
    for n in ("latent_pi.2.weight", "latent_pi.2.bias", "mu.weight", "mu.bias"):  # the first layer comes folded
        np.testing.assert_allclose(handed_out.weights[n], averaged[n].numpy(), rtol=1e-5, atol=1e-6)
    assert not np.allclose(handed_out.weights["mu.weight"], t._policy().weights["mu.weight"])
    seed = EVAL_SEED + t.config.seed
    assert record.eval_return == pytest.approx(evaluate(handed_out, "Hopper-v5", 1, seed=seed).mean())
    assert record.eval_return_live == pytest.approx(evaluate(t._policy(), "Hopper-v5", 1, seed=seed).mean())


def test_without_the_average_the_live_actor_is_handed_out(fleet):
    t = trainer(fleet, tiny("bc_d_opt", actor_average=0.0))
    record = t.step()
    assert t.average is None and record.eval_return_live is None
    for key, value in t._policy().weights.items():
        np.testing.assert_array_equal(t.policy().weights[key], value)
    with pytest.raises(ValueError, match=r"actor_average must lie in \[0, 1\)"):
        tiny(actor_average=1.0)


def test_resume_refuses_a_different_fleet(fleet, tmp_path):
    trainer(fleet, tiny("bc"), checkpoint_dir=tmp_path).step()
    dataset = fleet[0]
    other = FleetDataset.from_arrays({d.demonstrator_id: (d.states[1:], d.actions[1:]) for d in dataset})
    with pytest.raises(ValueError, match="different fleet"):
        Stage2Trainer.resume(tmp_path, other)


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_runs_an_iteration(fleet, name):
    seen = []
    t = trainer(fleet, tiny(name))
    [record] = t.run(1, progress=seen.append)
    assert seen == [record] and np.isfinite(record.eval_return)
    if METHODS[name].learns_from_reward:
        assert record.env_steps == TINY["sac"].learning_starts + TINY["env_steps"]
        assert all(np.isfinite(v) for v in (record.loss_f, record.loss_demo, record.loss_agent, record.loss_mixup))
        assert record.f_agent < record.f_agent_before
    else:
        assert record.env_steps == 0 and np.isfinite(record.bc_loss)
    if METHODS[name].selects_d_opt:  # the positives are Stage 1's pick, not all of D
        assert 0 < record.d_opt_size < fleet[0].num_samples
    if METHODS[name].uses_ground_truth:
        assert record.d_opt_size == int(np.concatenate(fleet[1].aligned(fleet[0])).sum())
    if name == "wgail":
        assert t.weights is not None and not np.allclose(t.weights, 1.0) and t.weights.mean() == pytest.approx(1.0)


def test_ground_truth_is_refused_outside_oracle_configurations(fleet):
    dataset, truth, model = fleet
    with pytest.raises(ValueError, match="oracle"):
        Stage2Trainer("Hopper-v5", dataset, tiny(), model=model, alpha=ALPHAS, truth=truth)
    with pytest.raises(ValueError, match="oracle"):
        Stage2Trainer("Hopper-v5", dataset, tiny("gail_os_oracle"))


def test_a_fleet_of_another_robot_is_refused_before_training(fleet):
    dataset, _, model = fleet
    walker = "Walker2d-v5"  # observes 17 and acts with 6; the fleet is Hopper's 11 / 3
    with pytest.raises(FleetError, match=f"state dim 11 and action dim 3, but {walker} observes 17 and acts with 6"):
        Stage2Trainer(walker, dataset, tiny(), model=model, alpha=ALPHAS)


def clone_error(t: Stage2Trainer) -> float:
    """MSE of the deterministic actor against the positives' actions, in SAC's [-1, 1] units."""
    states, actions = t._split(t.x[t.positives])
    obs, target = torch.as_tensor(states), torch.as_tensor(scaled_actions(t.sac, actions))
    with torch.no_grad():
        return torch.nn.functional.mse_loss(t.sac.actor(obs, deterministic=True), target).item()


def test_bc_init_clones_d_opt_before_sac_starts(fleet):
    t = trainer(fleet, tiny("scoring_bc_init", bc_init_steps=300))
    untrained = clone_error(t)
    [record] = t.run(1)
    assert record.bc_init_loss < 0.5 * untrained and record.bc_loss is None  # the clone fitted D_opt, then SAC
    assert record.env_steps == TINY["sac"].learning_starts + TINY["env_steps"]
    with pytest.raises(ValueError, match="are for RL methods"):
        dataclasses.replace(METHODS["bc"], bc_init_steps=10)


@pytest.mark.parametrize("name", ["scoring_bc", "scoring_rlpd_bc"])  # positives drawn apart / the minibatch's own
def test_cloning_in_the_actor_loss_keeps_the_actor_on_d_opt(fleet, name):
    errors = {}
    for weight in (0.0, 0.4):
        # an actor step per env step, so that 3 tiny iterations move an uncloned actor far enough to compare
        sac = dataclasses.replace(TINY["sac"], train_freq=1)
        t = trainer(fleet, tiny(name, bc_init_steps=300, bc_weight=weight, sac=sac))
        records = t.run(3)
        errors[weight] = clone_error(t)
        if weight:  # the cloning term's MSE is logged per iteration, the clone's apart from it
            assert all(np.isfinite(r.bc_loss) for r in records) and np.isfinite(records[0].bc_init_loss)
    assert errors[0.4] < 0.5 * errors[0.0]


def test_demonstration_replay_fills_its_share_of_every_minibatch_with_d_opts_transitions(fleet):
    t = trainer(fleet, tiny("scoring_rlpd"))
    [record] = t.run(1)
    assert isinstance(t.sac.critic.qf0[1], torch.nn.LayerNorm)
    assert isinstance(t.sac.critic_target.qf1[4], torch.nn.LayerNorm)
    buf = t.sac.replay_buffer
    successor = successor_rows(fleet[0])
    starts = np.intersect1d(t.positives, np.flatnonzero(successor >= 0))
    assert record.demo_transitions == len(starts) > 0
    batch = buf.sample(64)
    assert len(batch.observations) == 64
    demo_obs = batch.observations[32:].numpy()
    states = t._split(t.x)[0]
    rows = [int(np.flatnonzero((states == o).all(axis=1))[0]) for o in demo_obs]
    assert set(rows) <= set(starts.tolist())  # only D_opt's transitions
    np.testing.assert_array_equal(batch.next_observations[32:].numpy(), states[successor[rows]])
    assert not batch.dones[32:].any()
    expected = log_score(t.f, *t._split(t.x[rows]), t.config.log_f_floor, t.config.shift_reward)
    np.testing.assert_allclose(batch.rewards[32:, 0].numpy(), expected, rtol=1e-6)


def test_terminated_rows_are_early_episode_ends_with_another_episode_recorded_after():
    states = np.arange(16, dtype=np.float32).reshape(8, 2)
    actions = np.zeros((8, 1), np.float32)
    dataset = FleetDataset.from_arrays(
        {"a": (states[:6], actions[:6]), "b": (states[6:] + 100, actions[6:])},
        episodes={"a": np.array([0, 0, 0, 1, 1, 1]), "b": np.array([4, 5])},
        steps={"a": np.array([0, 1, 2, 0, 1, 2]), "b": np.array([8, 0])},
    )
    # a: episode 0 ends at step 2 and episode 1 follows; episode 1 is the recording's last (cut by
    # the budget, perhaps); b: episode 4 ends at step 8, which is the time limit's last step at 9
    np.testing.assert_array_equal(
        terminated_rows(dataset, None), [False, False, True, False, False, False, True, False]
    )
    np.testing.assert_array_equal(terminated_rows(dataset, 9), [False, False, True, False, False, False, False, False])


def test_demonstration_terminals_make_d_opts_early_episode_ends_terminal_transitions(fleet):
    t = trainer(fleet, tiny("scoring_rlpd", demo_terminals=True))
    [record] = t.run(1)
    buf = t.sac.replay_buffer
    ended = terminated_rows(fleet[0], 1000)  # Hopper-v5's time limit
    successor = successor_rows(fleet[0])
    starts = np.intersect1d(t.positives, np.flatnonzero((successor >= 0) | ended))
    assert record.demo_transitions == len(starts) and np.intersect1d(starts, np.flatnonzero(ended)).size > 0
    states = t._split(t.x)[0]
    batch = buf.sample(4096)
    rows = [int(np.flatnonzero((states == o).all(axis=1))[0]) for o in batch.observations[2048:].numpy()]
    np.testing.assert_array_equal(batch.dones[2048:, 0].numpy().astype(bool), ended[rows])
    assert ended[rows].any()
    with pytest.raises(ValueError, match="demo_terminals"):
        dataclasses.replace(METHODS["scoring"], demo_terminals=True)


def test_successor_rows_follow_steps_inside_episodes_only():
    states = np.arange(14, dtype=np.float32).reshape(7, 2)
    states[3, 0] = np.nan  # dropped: step 3 of episode 0 has no recorded successor
    actions = np.zeros((7, 1), np.float32)
    dataset = FleetDataset.from_arrays(
        {"a": (states, actions), "b": (states[:2] + 100, actions[:2])},
        episodes={"a": np.array([0, 0, 0, 0, 0, 1, 1]), "b": np.array([4, 4])},
        steps={"a": np.array([0, 1, 2, 3, 4, 0, 2]), "b": np.array([7, 8])},
    )
    # a keeps input rows 0,1,2,4,5,6 (steps 0,1,2 | 4 | episode 1: 0, 2); b's two rows follow on
    np.testing.assert_array_equal(successor_rows(dataset), [1, 2, -1, -1, -1, -1, 7, -1])
    unnumbered = FleetDataset.from_arrays({"a": (states, actions), "b": (states, actions)})
    with pytest.raises(FleetError, match="episode and step numbers.*demo_ratio = 0"):
        successor_rows(unnumbered)
    with pytest.raises(FleetError, match="episode and step numbers.*demo_terminals off"):
        terminated_rows(unnumbered, 1000)
