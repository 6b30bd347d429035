"""Simulated demonstrators: SAC actors trained on the true reward, stored as small safetensors files.

Only the actor is kept (a few hundred kB): that is all a recorder needs to act, and it keeps the
shipped checkpoints small. Inference is plain numpy so recording does not pay torch's overhead.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from hetero_il_ros.core.atomic import atomic_write, atomic_write_text

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
_LAYERS = ("latent_pi.0", "latent_pi.2", "mu", "log_std")


@dataclass
class DemonstratorPolicy:
    """A tanh-squashed Gaussian MLP actor (the layout of stable-baselines3's SAC actor)."""

    weights: dict[str, np.ndarray]
    action_low: np.ndarray
    action_high: np.ndarray
    metadata: dict

    @classmethod
    def load(cls, path: str | Path) -> DemonstratorPolicy:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"demonstrator checkpoint {path} does not exist")
        tensors = load_file(str(path))
        missing = [f"{n}.{p}" for n in _LAYERS for p in ("weight", "bias") if f"{n}.{p}" not in tensors]
        if missing:
            raise ValueError(f"{path}: not a demonstrator actor, missing tensors {missing}")
        meta_path = path.with_suffix(".json")
        metadata = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        return cls(
            weights={k: v.astype(np.float64) for k, v in tensors.items() if k not in ("action_low", "action_high")},
            action_low=tensors["action_low"].astype(np.float64),
            action_high=tensors["action_high"].astype(np.float64),
            metadata=metadata,
        )

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in self.weights.items()}
        tensors["action_low"] = self.action_low.astype(np.float32)
        tensors["action_high"] = self.action_high.astype(np.float32)
        atomic_write(path, lambda tmp: save_file(tensors, tmp))
        atomic_write_text(path.with_suffix(".json"), json.dumps(self.metadata, indent=2, sort_keys=True))

    @property
    def obs_dim(self) -> int:
        return int(self.weights["latent_pi.0.weight"].shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.weights["mu.weight"].shape[0])

    def _layer(self, name: str, x: np.ndarray) -> np.ndarray:
        return x @ self.weights[f"{name}.weight"].T + self.weights[f"{name}.bias"]

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Deterministic action (the Gaussian mean) when rng is None, else a sampled one."""
        h = np.maximum(self._layer("latent_pi.0", np.asarray(obs, np.float64)), 0.0)
        h = np.maximum(self._layer("latent_pi.2", h), 0.0)
        pre = self._layer("mu", h)
        if rng is not None:
            log_std = np.clip(self._layer("log_std", h), LOG_STD_MIN, LOG_STD_MAX)
            pre = pre + np.exp(log_std) * rng.standard_normal(pre.shape)
        squashed = np.tanh(pre)
        return self.action_low + 0.5 * (squashed + 1.0) * (self.action_high - self.action_low)


def policy_from_sb3(model, metadata: dict) -> DemonstratorPolicy:
    """Snapshot the actor of an SB3 SAC model; an affine features extractor is folded into the first layer."""
    actor = model.policy.actor
    state = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in actor.state_dict().items()}
    weights = {k: v for k, v in state.items() if k.split(".")[0] in ("latent_pi", "mu", "log_std")}
    fold = getattr(actor.features_extractor, "fold_into", None)  # stage2.actor.StandardisedStates
    if fold is not None:
        weights["latent_pi.0.weight"], weights["latent_pi.0.bias"] = fold(
            weights["latent_pi.0.weight"], weights["latent_pi.0.bias"]
        )
    space = model.action_space
    return DemonstratorPolicy(
        weights=weights,
        action_low=np.asarray(space.low, np.float64),
        action_high=np.asarray(space.high, np.float64),
        metadata=metadata,
    )


def evaluate(policy, env_id: str, episodes: int, seed: int) -> np.ndarray:
    """Undiscounted true return of `policy` (anything with `act(obs)`, acting by its mean) over `episodes` episodes."""
    import gymnasium as gym

    env = gym.make(env_id)
    returns = np.zeros(episodes)
    for ep in range(episodes):
        if hasattr(policy, "reset"):
            policy.reset()
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs))
            returns[ep] += reward
            done = terminated or truncated
    env.close()
    return returns


def train_demonstrator(
    env_id: str,
    out_dir: str | Path,
    total_steps: int,
    eval_every: int = 10_000,
    eval_episodes: int = 10,
    seed: int = 0,
    progress: bool = True,
    train_freq: int = 1,
    gamma: float = 0.99,
) -> list[dict]:
    """Train SAC (SB3 defaults but `train_freq`) on the true reward; snapshot and evaluate the actor every `eval_every`.

    `train_freq` 2 (one gradient step per 2 env steps) ran 1.9x as many env steps/s here with a
    similar return per env step (`bench/sac_settings.py` screens such settings).
    `gamma` is SB3's discount; Swimmer needs one close to 1 (0.9999): its reward for forward
    speed only pays off over hundreds of steps of a coordinated stroke.

    Every snapshot is kept (`step_<n>.safetensors` + `.json`) so optimal and suboptimal checkpoints
    can be chosen afterwards from measured returns; `log.json` lists them all.
    """
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log: list[dict] = []
    started = time.monotonic()
    trainer = "sb3 SAC defaults" + (f", train_freq {train_freq}" if train_freq != 1 else "")
    trainer += f", gamma {gamma}" if gamma != 0.99 else ""

    class Snapshot(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                meta = {"env_id": env_id, "step": self.num_timesteps, "seed": seed, "trainer": trainer}
                policy = policy_from_sb3(self.model, meta)
                returns = evaluate(policy, env_id, eval_episodes, seed=10_000 + seed)
                meta.update(
                    return_mean=float(returns.mean()),
                    return_std=float(returns.std()),
                    eval_episodes=eval_episodes,
                    wall_time_s=time.monotonic() - started,
                )
                policy.save(out_dir / f"step_{self.num_timesteps:07d}.safetensors")
                log.append(meta)
                atomic_write_text(out_dir / "log.json", json.dumps(log, indent=2))
                print(
                    f"[{env_id}] step {self.num_timesteps}: return {returns.mean():.1f} ± {returns.std():.1f}",
                    flush=True,
                )
            return True

    model = SAC("MlpPolicy", gym.make(env_id), seed=seed, device="cpu", verbose=0, train_freq=train_freq, gamma=gamma)
    model.learn(total_timesteps=total_steps, callback=Snapshot(), progress_bar=progress)
    return log
