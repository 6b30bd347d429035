"""The optimality scoring model f(s, a) in [0, 1]: an MLP with a sigmoid output.

Input normalisation is part of the model (buffers), computed once from the fleet, so a saved
model scores raw (s, a) exactly as it did in training. It is robust — median and interquartile
range, then clipped to ±CLIP — because recordings carry outliers: a garbled MCAP chunk without
CRCs decodes to finite garbage (values of 1e30 were seen), and one such row in a mean/std
normalisation squashes every other sample to the same input. Saved as safetensors + JSON metadata.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from hetero_il_ros.core.atomic import atomic_write, atomic_write_text

SCORE_BATCH = 65_536  # rows per forward pass when scoring: bounds memory, not a tuning knob
CLIP = 10.0  # normalised inputs beyond this many robust scales are clipped


class ScoringModel(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        self.state_dim, self.action_dim, self.hidden = state_dim, action_dim, tuple(hidden)
        dims = [state_dim + action_dim, *self.hidden]
        layers: list[nn.Module] = []
        for d_in, d_out in itertools.pairwise(dims):
            layers += [nn.Linear(d_in, d_out), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("center", torch.zeros(state_dim + action_dim))
        self.register_buffer("scale", torch.ones(state_dim + action_dim))

    def set_normalisation(self, x: np.ndarray) -> None:
        """Per input: center = median, scale = IQR / 1.349 (the std of a Gaussian), std where the IQR is 0."""
        x = np.asarray(x, np.float64)
        q25, center, q75 = np.percentile(x, [25, 50, 75], axis=0)
        scale = (q75 - q25) / 1.349
        flat = scale < 1e-9
        if flat.any():
            scale[flat] = x[:, flat].std(axis=0)
        self.center.copy_(torch.as_tensor(center, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(np.maximum(scale, 1e-6), dtype=torch.float32))

    def logit(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(((x - self.center) / self.scale).clamp(-CLIP, CLIP)).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logit(x))

    @torch.no_grad()
    def score(self, x: np.ndarray) -> np.ndarray:
        """f for raw (N, state_dim + action_dim) rows, as float32, in bounded-size batches."""
        device = self.center.device
        out = np.empty(len(x), dtype=np.float32)
        for start in range(0, len(x), SCORE_BATCH):
            chunk = torch.as_tensor(np.asarray(x[start : start + SCORE_BATCH], np.float32), device=device)
            out[start : start + len(chunk)] = self(chunk).cpu().numpy()
        return out

    @torch.no_grad()
    def flip(self) -> None:
        """f <- 1 - f exactly: sigmoid(-z) = 1 - sigmoid(z), so negate the output layer."""
        last = self.net[-1]
        last.weight.neg_()
        last.bias.neg_()

    def save(self, directory: str | Path, metadata: dict) -> Path:
        """Write `model.safetensors` and `model.json` into `directory`, each atomically."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta = {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "hidden": list(self.hidden),
            "torch": torch.__version__,
            **metadata,
        }
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        atomic_write(directory / "model.safetensors", lambda p: save_file(tensors, p))
        atomic_write_text(directory / "model.json", json.dumps(meta, indent=2, sort_keys=True))
        return directory

    @classmethod
    def load(cls, directory: str | Path, device: str = "cpu") -> tuple[ScoringModel, dict]:
        directory = Path(directory)
        meta_path, weights_path = directory / "model.json", directory / "model.safetensors"
        for p in (meta_path, weights_path):
            if not p.is_file():
                raise FileNotFoundError(f"no scoring model at {directory}: {p.name} is missing")
        meta = json.loads(meta_path.read_text())
        model = cls(meta["state_dim"], meta["action_dim"], meta["hidden"])
        model.load_state_dict(load_file(str(weights_path)))
        return model.to(device).eval(), meta
