"""SAC's whole training state as safetensors + JSON + npz, so that resuming never unpickles anything.

SB3's own `save` (cloudpickle inside sac.zip) and `save_replay_buffer` (pickle) run code from the
files they load: whoever can write a checkpoint folder could run code as the next user of it. Here
the model is rebuilt from the run's configuration (as a fresh run builds it) and only data is
loaded into it:
    sac.safetensors   the policy (actor, critics, target critics), log α, every optimiser's tensors,
                      and the torch RNG state; a file format with no code in it
    sac.json          counters, the optimisers' hyperparameters and scalar state, the episode log
    replay.npz        the replay buffer's arrays and its write position (read with allow_pickle=False)
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

WEIGHTS, META, REPLAY = "sac.safetensors", "sac.json", "replay.npz"
# SB3's counters that decide what the next `learn` does (learning-rate schedule, logging, step counts)
COUNTERS = ("num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_n_updates", "_episode_num")
FLOAT_COUNTERS = ("_current_progress_remaining",)
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed safely or exactly; the message says which file and why."""


def optimizers(sac) -> dict[str, torch.optim.Optimizer]:
    """SAC's optimisers by name."""
    found = {
        "actor": sac.actor.optimizer,
        "critic": sac.critic.optimizer,
    }
    if sac.ent_coef_optimizer is not None:
        found["ent_coef"] = sac.ent_coef_optimizer
    return found


def optimizer_to_flat(name: str, optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimiser's state_dict split into named tensors and a JSON-able rest."""
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, entries in state["state"].items():
        for key, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{name}.{pid}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[key] = value
    groups = [{k: list(v) if isinstance(v, tuple) else v for k, v in g.items()} for g in state["param_groups"]]
    return tensors, {"param_groups": groups, "scalars": scalars, "tensor_keys": sorted(tensors)}


def optimizer_from_flat(name: str, optimizer: torch.optim.Optimizer, tensors: dict, meta: dict) -> None:
    """Load what `optimizer_to_flat` wrote; tuple-valued hyperparameters (Adam's betas) become tuples again."""
    state: dict[int, dict] = {}
    for key in meta["tensor_keys"]:
        _, _, pid, field = key.split(".", 3)
        state.setdefault(int(pid), {})[field] = tensors[key]
    for pid, values in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(values)
    groups = [
        {k: tuple(v) if isinstance(v, list) and k != "params" else v for k, v in g.items()}
        for g in meta["param_groups"]
    ]
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, RuntimeError) as err:
        raise CheckpointError(f"optimiser {name!r} does not fit this run's model: {err}") from err


def save_sac(
    sac, directory: Path, torch_rng: torch.Tensor, extra_optimizers: dict | None = None, replay: bool = True
) -> None:
    """Write SAC's state (and `extra_optimizers`, e.g. f's; the replay buffer if `replay`) into `directory`."""
    tensors = {f"policy.{k}": v.detach().cpu().contiguous() for k, v in sac.policy.state_dict().items()}
    tensors["torch_rng"] = torch_rng
    if isinstance(getattr(sac, "log_ent_coef", None), torch.Tensor):
        tensors["log_ent_coef"] = sac.log_ent_coef.detach().cpu().contiguous()
    meta: dict = {"optimizers": {}}
    for name, optimizer in (optimizers(sac) | (extra_optimizers or {})).items():
        flat, rest = optimizer_to_flat(name, optimizer)
        tensors |= flat
        meta["optimizers"][name] = rest
    meta["counters"] = {k: int(getattr(sac, k)) for k in COUNTERS} | {k: float(getattr(sac, k)) for k in FLOAT_COUNTERS}
    meta["ep_info_buffer"] = [] if sac.ep_info_buffer is None else [dict(e) for e in sac.ep_info_buffer]
    save_file(tensors, str(directory / WEIGHTS))
    (directory / META).write_text(json.dumps(meta))
    if replay:
        rb = sac.replay_buffer
        used = rb.buffer_size if rb.full else rb.pos  # the unwritten rest of the buffer is zeros
        arrays = {k: getattr(rb, k)[:used] for k in REPLAY_ARRAYS}
        with open(directory / REPLAY, "wb") as fh:
            np.savez(fh, **arrays, pos=np.int64(rb.pos), full=np.bool_(rb.full))


def load_sac(sac, directory: Path, extra_optimizers: dict | None = None, replay: bool = True) -> torch.Tensor:
    """Load `save_sac`'s files into a freshly built `sac` of the same configuration; the torch RNG state.

    Only data is read: safetensors, JSON and npz without pickle. Every array must have the shape and
    dtype the fresh model has, so a checkpoint of another configuration is refused, not half-loaded."""
    for name in (WEIGHTS, META, REPLAY) if replay else (WEIGHTS, META):
        if not (directory / name).is_file():
            raise CheckpointError(
                f"{directory}: {name} is missing; this is not a complete checkpoint of this version "
                "(checkpoints with pickled sac.zip/replay_buffer.pkl are never loaded: start a new run "
                "in an empty folder)"
            )
    try:
        tensors = load_file(str(directory / WEIGHTS))
        meta = json.loads((directory / META).read_text())
    except Exception as err:  # safetensors raises its own types on a damaged header
        raise CheckpointError(f"{directory}: {WEIGHTS} or {META} is damaged ({type(err).__name__}: {err})") from err
    policy = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    try:
        sac.policy.load_state_dict(policy)
    except RuntimeError as err:
        raise CheckpointError(f"{directory / WEIGHTS}: the policy does not fit this run's model: {err}") from err
    if "log_ent_coef" in tensors:
        with torch.no_grad():
            sac.log_ent_coef.copy_(tensors["log_ent_coef"])
    for name, optimizer in (optimizers(sac) | (extra_optimizers or {})).items():
        if name not in meta["optimizers"]:
            raise CheckpointError(f"{directory / META}: no state for optimiser {name!r}")
        optimizer_from_flat(name, optimizer, tensors, meta["optimizers"][name])
    for key, value in meta["counters"].items():
        setattr(sac, key, value)
    if meta["ep_info_buffer"]:  # SB3 makes both buffers on the first `learn` when they are None
        sac.ep_info_buffer = deque(meta["ep_info_buffer"], maxlen=sac._stats_window_size)
        sac.ep_success_buffer = deque(maxlen=sac._stats_window_size)
    if replay:
        _load_replay(sac.replay_buffer, directory / REPLAY)
    return tensors["torch_rng"]


def _load_replay(rb, path: Path) -> None:
    """The saved rows into the fresh buffer's preallocated arrays, after checking they fit."""
    try:
        with np.load(path, allow_pickle=False) as arrays:
            pos, full = int(arrays["pos"]), bool(arrays["full"])
            used = rb.buffer_size if full else pos
            for key in REPLAY_ARRAYS:
                value, want = arrays[key], getattr(rb, key)
                if value.shape != (used, *want.shape[1:]) or value.dtype != want.dtype:
                    raise CheckpointError(
                        f"{path}: {key} is {value.dtype}{value.shape}, expected {want.dtype}"
                        f"{(used, *want.shape[1:])} for this run's buffer at position {pos}"
                    )
                want[:used] = value
    except CheckpointError:
        raise
    except Exception as err:  # a damaged npz (zipfile, zlib and numpy each raise their own), or object arrays
        raise CheckpointError(f"{path}: the replay buffer cannot be read ({type(err).__name__}: {err})") from err
    rb.pos, rb.full = pos, full
