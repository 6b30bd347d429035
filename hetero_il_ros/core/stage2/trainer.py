"""Stage 2 (Algorithm 2): SAC on the learned reward log f, with f refined against the agent, as one
resumable trainer that a script or a ROS node drives an iteration at a time.

One iteration (`step`), in Algorithm 2's order:
  1. D_π = the last `agent_window` transitions the agent collected (before the first iteration,
     SB3's `learning_starts` uniformly random warm-up steps);
  2. update f on Eq. 8 (refinement.py);
  3. unless frozen, relabel D_opt = top-k of f over D and apply the early-stop rule (selection.py);
  4. recompute every reward in the replay buffer with the new f (reward.py);
  5. SAC learns `env_steps` steps on log f, which collects the next D_π;
  6. evaluate the deterministic actor on the true reward, log, checkpoint.
Behaviour cloning (reward_model="none") replaces 1-5 by `bc_steps` actor updates.

The env is reset and reseeded from the iteration number at the start of every `learn`, so episodes
are cut at iteration boundaries and a resumed run restarts the env exactly as an uninterrupted one.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.demonstrators import DemonstratorPolicy, evaluate, policy_from_sb3
from hetero_il_ros.core.em import Stage1Result
from hetero_il_ros.core.errors import FleetError
from hetero_il_ros.core.pooling import pool_fleet
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage2.actor import actor_log_prob, behaviour_cloning, scaled_actions, standardisation_kwargs
from hetero_il_ros.core.stage2.averaging import ActorAverage
from hetero_il_ros.core.stage2.checkpoint import (
    capture_rng,
    checkpoint_name,
    latest_checkpoint,
    restore_rng,
    write_checkpoint,
)
from hetero_il_ros.core.stage2.config import Stage2Config
from hetero_il_ros.core.stage2.critics import LayerNormSACPolicy
from hetero_il_ros.core.stage2.demo_replay import DemoReplayBuffer, successor_rows, terminated_rows
from hetero_il_ros.core.stage2.learner import Cloning, Stage2SAC
from hetero_il_ros.core.stage2.refinement import Refiner, wgail_weights
from hetero_il_ros.core.stage2.reward import LogScoreReward, buffer_transitions, log_score, relabel_replay_buffer
from hetero_il_ros.core.stage2.sac_state import CheckpointError, load_sac, save_sac
from hetero_il_ros.core.stage2.selection import (
    RelabelState,
    initial_d_opt,
    next_relabel_state,
    set_changes,
    top_k_indices,
)

EVAL_SEED = 777_000  # + config.seed: the same start states every iteration and for every method (paired curves)
TRAIN_SEED = 100_000  # env seed of iteration t: config.seed * TRAIN_SEED + 2t (+1 for the warm-up)


@dataclass(frozen=True)
class IterationRecord:
    """Everything measured in one iteration (None: does not apply to this configuration)."""

    iteration: int
    env_steps: int  # cumulative env steps, the warm-up included
    eval_return: float  # mean true return of the deterministic actor handed out (the average, when configured)
    eval_return_std: float
    surrogate_reward: float | None  # mean learned reward per step over this iteration's transitions
    loss_f: float | None  # Eq. 8 and its three terms, means over this iteration's updates of f
    loss_demo: float | None
    loss_agent: float | None
    loss_mixup: float | None
    f_demos: float | None  # mean f over D after the update
    f_positives_before: float | None  # mean f over the positives of this update (D_opt before relabelling)
    f_positives: float | None
    f_agent_before: float | None  # mean f over D_π, before and after the update
    f_agent: float | None
    d_opt_size: int  # size of the positive set after this iteration
    d_opt_changes: int | None  # Δ_t; None when D_opt was not relabelled
    stable_streak: int | None  # consecutive iterations with Δ_t < δ
    d_opt_frozen: bool | None
    bc_loss: float | None  # BC: mean MSE of this iteration's updates; bc_weight: of the cloning term in SAC
    timing: dict[str, float] = field(default_factory=dict)  # seconds per phase, SAC env steps/s
    bc_init_loss: float | None = None  # bc_init_steps: mean MSE of the clone SAC starts from (iteration 1)
    demo_transitions: int | None = None  # demo_ratio: the positives' transitions SAC's minibatches draw from
    eval_return_live: float | None = None  # actor_average: mean true return of the live actor


Progress = Callable[[IterationRecord], None]


def _check_dims(env: gym.Env, env_id: str, dataset: FleetDataset) -> None:
    """The fleet must be a recording of this task's robot: its samples become the policy's inputs
    and targets, and a mismatch would otherwise surface as a shape error deep inside SAC or BC."""
    state_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if (dataset.state_dim, dataset.action_dim) != (state_dim, action_dim):
        raise FleetError(
            f"the fleet has state dim {dataset.state_dim} and action dim {dataset.action_dim}, but {env_id} "
            f"observes {state_dim} and acts with {action_dim}: train in the task the fleet was recorded in "
            "(env_id / --env)"
        )


class Stage2Trainer:
    """Algorithm 2 and its baselines; `run` or `step`, then `policy()` for the result.

    `model`/`alpha`: the Stage 1 scoring model and α̂ (required for reward_model="scoring"; the
    model is copied, never changed in place). `truth` is accepted only by oracle configurations.
    With `checkpoint_dir`, every iteration is checkpointed there and `resume` continues it.
    `stage1`: what the Stage 1 result was (its run id and trust verdict), stamped as `stage1` into
    the metadata of every policy handed out or checkpointed, so that no policy file loses it.
    """

    def __init__(
        self,
        env_id: str,
        dataset: FleetDataset,
        config: Stage2Config,
        *,
        model: ScoringModel | None = None,
        alpha: np.ndarray | None = None,
        truth: GroundTruth | None = None,
        checkpoint_dir: str | Path | None = None,
        stage1: dict | None = None,
    ):
        uses_stage1 = config.reward_model == "scoring" or config.selects_d_opt
        if uses_stage1 and (model is None or alpha is None):
            raise ValueError("scoring and D_opt start from the Stage 1 fit: pass model= and alpha=")
        if config.uses_ground_truth != (truth is not None):
            raise ValueError(
                "ground truth is read only by oracle configurations (demos='oracle_optimal'), and they need it"
            )
        if config.reward_model == "gail":
            torch.manual_seed(config.seed)
            f = ScoringModel(dataset.state_dim, dataset.action_dim, config.f_hidden)
            f.set_normalisation(dataset.features()[0])
        else:
            f = copy.deepcopy(model).cpu().eval() if uses_stage1 else None
        self._setup(env_id, dataset, config, f, alpha, checkpoint_dir)
        self.stage1 = stage1
        if config.uses_ground_truth:
            self.positives = np.flatnonzero(np.concatenate(truth.aligned(dataset)))
        elif config.selects_d_opt:
            self.positives = initial_d_opt(self._demo_scores(self.f.score(self.x)))
        else:
            self.positives = np.arange(len(self.x))
        self.weights = np.ones(len(self.positives)) if config.demo_weights == "wgail" else None

    @classmethod
    def from_stage1(cls, env_id: str, dataset: FleetDataset, result: Stage1Result, config: Stage2Config, **kwargs):
        """Start from a Stage 1 fit: its model, its α̂ and its a'."""
        config = dataclasses.replace(config, alpha_prime=result.config.alpha_prime)
        return cls(env_id, dataset, config, model=result.model, alpha=result.alpha, **kwargs)

    @classmethod
    def resume(cls, checkpoint_dir: str | Path, dataset: FleetDataset) -> Stage2Trainer:
        """The trainer exactly as it was after its last checkpointed iteration (same fleet required).

        Nothing is unpickled: SAC is rebuilt from the checkpoint's configuration and its state loaded
        from safetensors, JSON and npz (sac_state.py); files of any other kind in the folder are ignored."""
        ckpt = latest_checkpoint(checkpoint_dir)
        try:
            state = json.loads((ckpt / "state.json").read_text())
        except (OSError, ValueError) as err:
            raise CheckpointError(f"{ckpt / 'state.json'} cannot be read ({err}): not a resumable checkpoint") from err
        if state["fleet"] != dataset.digest():
            raise ValueError(f"{ckpt} was written for a different fleet than the one given")
        config = Stage2Config.from_dict(state["config"])
        try:
            f = ScoringModel.load(ckpt / "f")[0] if (ckpt / "f").is_dir() else None
            with np.load(ckpt / "arrays.npz", allow_pickle=False) as arrays:
                positives = arrays["positives"]
                weights = arrays["weights"] if "weights" in arrays else None
        except Exception as err:  # safetensors, zipfile and numpy each raise their own types on damage
            raise CheckpointError(f"{ckpt}: f/ or arrays.npz is damaged ({type(err).__name__}: {err})") from err
        self = cls.__new__(cls)
        self._setup(state["env_id"], dataset, config, f, state["alpha"], checkpoint_dir)
        torch_rng = load_sac(self.sac, ckpt, self._extra_optimizers(), replay=config.learns_from_reward)
        if self.average is not None:
            self.average.load(ckpt)
        self.positives, self.weights = positives, weights
        self.stage1 = state.get("stage1")
        self.iteration = state["iteration"]
        self.relabel_state = RelabelState(**state["relabel"])
        self.log = [IterationRecord(**r) for r in state["log"]]
        restore_rng(state["rng"], torch_rng, self.rng)  # last: building SAC reseeds the globals
        return self

    def _extra_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimisers a checkpoint keeps besides SAC's own: f's, when f is refined."""
        return {} if self.refiner is None else {"f": self.refiner.optimizer}

    def _setup(
        self,
        env_id: str,
        dataset: FleetDataset,
        config: Stage2Config,
        f: ScoringModel | None,
        alpha: np.ndarray | list[float] | None,
        checkpoint_dir: str | Path | None,
    ) -> None:
        self.env_id, self.dataset, self.config, self.f = env_id, dataset, config, f
        self.alpha = None if alpha is None else np.asarray(alpha, np.float64)
        self.checkpoint_dir = None if checkpoint_dir is None else Path(checkpoint_dir)
        self.x, z = dataset.features()
        self.k = None  # top-k fraction, for D_opt only
        if config.selects_d_opt:
            self.k = config.top_k if config.top_k is not None else float(self.alpha.mean())
        self.rng = np.random.default_rng(config.seed)
        self.iteration, self.log, self.relabel_state = 0, [], RelabelState()
        env = gym.make(env_id)
        _check_dims(env, env_id, dataset)
        if config.learns_from_reward:
            env = LogScoreReward(env, self._reward)
        kwargs = config.sac.kwargs()
        if config.standardise_states:
            kwargs["policy_kwargs"].update(standardisation_kwargs(self._split(self.x)[0]))
        if config.demo_ratio:
            kwargs["replay_buffer_class"] = DemoReplayBuffer
            kwargs["replay_buffer_kwargs"] = {"demo_ratio": config.demo_ratio}
        policy = LayerNormSACPolicy if config.critic_layer_norm else "MlpPolicy"
        self.sac = Stage2SAC(policy, env, seed=config.seed, device="cpu", verbose=0, **kwargs)
        if config.demo_ratio:
            states, actions = self._split(self.x)
            demos = self.sac.replay_buffer
            ends = terminated_rows(dataset, env.spec.max_episode_steps) if config.demo_terminals else None
            demos.set_demonstrations(states, scaled_actions(self.sac, actions), successor_rows(dataset), ends)
        self.average = ActorAverage(self.sac.actor, config.actor_average) if config.actor_average else None
        self._cloned: tuple[np.ndarray, tuple[torch.Tensor, torch.Tensor]] | None = None  # D_opt's cloning targets
        if config.bc_weight:
            self.sac.cloning = Cloning(config.bc_weight, self._cloning_targets, config.bc_batch, self.rng)
        mu = dataset.sizes / dataset.num_samples
        refines = f is not None and config.learns_from_reward  # BC on D_opt only ranks with f
        self.refiner = Refiner(f, self.x, z, self.alpha, mu, config) if refines else None

    def _cloning_targets(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The positives' states and [-1, 1] actions as tensors, rebuilt only when D_opt changes."""
        if self._cloned is None or self._cloned[0] is not self.positives:
            states, actions = self._split(self.x[self.positives])
            tensors = torch.as_tensor(states), torch.as_tensor(scaled_actions(self.sac, actions))
            self._cloned = (self.positives, tensors)
        return self._cloned[1]

    def _reward(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return log_score(self.f, states, actions, self.config.log_f_floor, self.config.shift_reward)

    def run(self, iterations: int, progress: Progress | None = None) -> list[IterationRecord]:
        """Iterate until `iterations` are done in total (a resumed trainer continues its count)."""
        while self.iteration < iterations:
            record = self.step()
            if progress is not None:
                progress(record)
        return self.log

    def step(self) -> IterationRecord:
        """One iteration of Algorithm 2 (or of the configured baseline); logged, and checkpointed if asked."""
        started = time.monotonic()
        self.iteration += 1
        cfg, timing = self.config, {}
        if cfg.learns_from_reward:
            measured = self._reward_iteration(timing)
        else:
            t0 = time.monotonic()
            measured = {"bc_loss": self._clone(cfg.bc_steps)}
            timing["bc_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        returns = evaluate(self.policy(), self.env_id, cfg.eval_episodes, seed=EVAL_SEED + cfg.seed)
        if self.average is not None:
            live = evaluate(self._policy(), self.env_id, cfg.eval_episodes, seed=EVAL_SEED + cfg.seed)
            measured["eval_return_live"] = float(live.mean())
        timing["eval_s"] = time.monotonic() - t0
        timing["wall_s"] = time.monotonic() - started
        unset = {f.name: None for f in dataclasses.fields(IterationRecord)}
        record = IterationRecord(
            **{
                **unset,
                **measured,
                "iteration": self.iteration,
                "env_steps": int(self.sac.num_timesteps),
                "eval_return": float(returns.mean()),
                "eval_return_std": float(returns.std()),
                "d_opt_size": len(self.positives),
                "timing": timing,
            }
        )
        self.log.append(record)
        if self.checkpoint_dir is not None:
            self.save_checkpoint()
        return record

    def _reward_iteration(self, timing: dict[str, float]) -> dict:
        """Steps 1-5 of the module docstring; returns the measured fields of the iteration's record."""
        cfg, measured = self.config, {}
        if self.sac.num_timesteps == 0:
            if cfg.bc_init_steps:
                t0 = time.monotonic()
                measured["bc_init_loss"] = self._clone(cfg.bc_init_steps)
                timing["bc_s"] = time.monotonic() - t0
            self._learn(cfg.sac.learning_starts, warm_up=True)  # SB3 takes no gradient step before learning_starts
        t0 = time.monotonic()
        agent_x = np.concatenate(buffer_transitions(self.sac, cfg.agent_window or cfg.env_steps), axis=1)
        agent_x = agent_x.astype(np.float32)
        before_agent, before_pos = _mean(self.f.score(agent_x)), _mean(self.f.score(self.x[self.positives]))
        losses = self.refiner.update(agent_x, self.positives, self.weights, self.rng)
        scores = self.f.score(self.x)
        measured |= {
            "loss_f": losses.total,
            "loss_demo": losses.demo,
            "loss_agent": losses.agent,
            "loss_mixup": losses.mixup,
            "f_demos": _mean(scores),
            "f_positives_before": before_pos,
            "f_positives": _mean(scores[self.positives]),
            "f_agent_before": before_agent,
            "f_agent": _mean(self.f.score(agent_x)),
        }
        if cfg.selects_d_opt and cfg.relabel:
            measured.update(self._relabel(self._demo_scores(scores)))
        if cfg.demo_weights == "wgail" and self.iteration <= cfg.wgail_weight_iterations:
            f_pos = np.clip(scores[self.positives].astype(np.float64), 1e-7, 1 - 1e-7)
            log_pi = actor_log_prob(self.sac, *self._split(self.x[self.positives]))
            self.weights = wgail_weights(np.log(f_pos) - np.log1p(-f_pos), log_pi, cfg.wgail_beta)
        timing["f_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        relabel_replay_buffer(self.sac, self._reward)
        if cfg.demo_ratio:
            measured["demo_transitions"] = self._refresh_demonstrations()
        timing["relabel_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        self._learn(cfg.env_steps)
        timing["sac_s"] = time.monotonic() - t0
        timing["sac_steps_per_s"] = cfg.env_steps / timing["sac_s"]
        if cfg.bc_weight:
            measured["bc_loss"] = self.sac.cloning.take_losses()
        measured["surrogate_reward"] = _mean(self._reward(*buffer_transitions(self.sac, cfg.env_steps)))
        return measured

    def _refresh_demonstrations(self) -> int:
        """Demonstration replay follows D_opt and f: sample the positives' transitions, rewarded by the current f."""
        buf = self.sac.replay_buffer
        buf.set_rewards(self._reward(*self._split(self.x[buf.rows])))
        return buf.set_rows(self.positives)

    def _demo_scores(self, scores: np.ndarray) -> np.ndarray:
        """f on the demonstrations as D_opt ranks it: pooled over each episode when configured and known."""
        return np.concatenate(pool_fleet(self.dataset.split(scores), self.dataset, self.config.pool))

    def _relabel(self, scores: np.ndarray) -> dict:
        """Algorithm 2, lines 7-8: D_opt = top-k unless frozen; count Δ_t and apply the early-stop rule."""
        cfg = self.config
        if self.relabel_state.frozen:
            return {"stable_streak": self.relabel_state.streak, "d_opt_frozen": True}
        new = top_k_indices(scores, self.k)
        changes = set_changes(self.positives, new)
        self.positives = new
        # without early stopping the streak is still counted (when it would have fired), never acted on
        patience = cfg.patience if cfg.early_stop else sys.maxsize
        self.relabel_state = next_relabel_state(self.relabel_state, changes, cfg.delta, patience)
        return {
            "d_opt_changes": changes,
            "stable_streak": self.relabel_state.streak,
            "d_opt_frozen": self.relabel_state.frozen,
        }

    def _learn(self, steps: int, warm_up: bool = False) -> None:
        self.sac.env.seed(self.config.seed * TRAIN_SEED + 2 * self.iteration + int(warm_up))
        self.sac._last_obs = None  # SB3 then resets the (just reseeded) env first: see the module docstring
        self.sac.learn(steps, reset_num_timesteps=False, progress_bar=False)

    def _clone(self, steps: int) -> float:
        """`steps` updates of behaviour cloning of the actor on the positive set; the mean loss."""
        states, actions = self._split(self.x[self.positives])
        return behaviour_cloning(self.sac, states, actions, steps, self.config.bc_batch, self.rng)

    def _split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:, : self.dataset.state_dim], x[:, self.dataset.state_dim :]

    def policy(self) -> DemonstratorPolicy:
        """The deterministic actor handed out, as a small numpy policy (what evaluation plays): the
        averaged actor when `actor_average` is set, else the live one."""
        if self.average is None:
            return self._policy()
        with self.average.applied():
            return self._policy()

    def _policy(self) -> DemonstratorPolicy:
        meta = {"env_id": self.env_id, "stage2_iteration": self.iteration, "config": self.config.to_dict()}
        if self.stage1 is not None:
            meta["stage1"] = self.stage1
        return policy_from_sb3(self.sac, meta)

    def save_checkpoint(self) -> Path:
        """This iteration's checkpoint under checkpoint_dir (atomically), plus the actor in policies/."""
        if self.checkpoint_dir is None:
            raise ValueError("no checkpoint_dir was given")
        name = checkpoint_name(self.iteration)
        self.policy().save(self.checkpoint_dir / "policies" / f"{name}.safetensors")
        return write_checkpoint(self.checkpoint_dir, name, self._write)

    def _write(self, directory: Path) -> None:
        rng, torch_rng = capture_rng(self.rng)
        save_sac(self.sac, directory, torch_rng, self._extra_optimizers(), replay=self.config.learns_from_reward)
        if self.average is not None:
            self.average.save(directory)
        if self.f is not None:
            self.f.save(directory / "f", {"stage2_iteration": self.iteration})
        arrays = {"positives": self.positives} | ({} if self.weights is None else {"weights": self.weights})
        np.savez(directory / "arrays.npz", **arrays)
        state = {
            "env_id": self.env_id,
            "config": self.config.to_dict(),
            "alpha": None if self.alpha is None else self.alpha.tolist(),
            "fleet": self.dataset.digest(),
            "iteration": self.iteration,
            "relabel": asdict(self.relabel_state),
            "log": [asdict(r) for r in self.log],
            "rng": rng,
            "stage1": self.stage1,
        }
        (directory / "state.json").write_text(json.dumps(state))


def _mean(values: np.ndarray) -> float | None:
    return float(np.mean(values)) if len(values) else None
