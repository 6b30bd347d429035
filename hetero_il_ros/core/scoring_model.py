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


HEADS = ("paper", "components", "consensus")


def robust_scale(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column: center = median, scale = IQR / 1.349 (the std of a Gaussian), std where the IQR is 0."""
    x = np.asarray(x, np.float64)
    q25, center, q75 = np.percentile(x, [25, 50, 75], axis=0)
    scale = (q75 - q25) / 1.349
    flat = scale < 1e-9
    if flat.any():
        scale[flat] = x[:, flat].std(axis=0)
    return center, np.maximum(scale, 1e-6)


class ScoringModel(nn.Module):
    """f(s, a) in [0, 1], however the model behind it is built, so every user of f (Stage 2's reward,
    the scorer, the curation) reads it alike.

    head "paper": one logit, f = sigmoid. "components" (core/components.py): `outputs` logits of the
    latent components, f = P(optimal). "consensus" (core/consensus.py): `outputs` logits of who
    recorded the sample, q = softmax(logits / temperature), f = min_i q_i / W_i with the fitted
    shares W of π* (buffers, saved with the weights).
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (256, 256),
        outputs: int = 1,
        head: str = "paper",
    ):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        if (head == "paper") != (outputs == 1) or outputs < 1:
            raise ValueError(f"head {head!r} cannot have {outputs} outputs (the paper's has 1, the others >= 2)")
        self.state_dim, self.action_dim, self.hidden = state_dim, action_dim, tuple(hidden)
        self.outputs, self.head = outputs, head
        dims = [state_dim + action_dim, *self.hidden]
        layers: list[nn.Module] = []
        for d_in, d_out in itertools.pairwise(dims):
            layers += [nn.Linear(d_in, d_out), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], outputs))
        if head == "consensus":
            self.register_buffer("shared_weights", torch.full((outputs,), 1.0 / outputs))
            self.register_buffer("temperature", torch.ones(1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("center", torch.zeros(state_dim + action_dim))
        self.register_buffer("scale", torch.ones(state_dim + action_dim))

    def set_normalisation(self, x: np.ndarray) -> None:
        """Per input: the robust center and scale of `robust_scale`."""
        center, scale = robust_scale(x)
        self.center.copy_(torch.as_tensor(center, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """The last layer's output: (B, 1) for the paper's f, (B, outputs) logits otherwise; float32 even
        when the layers computed in bfloat16 (core/precision.py), so the heads and losses never do."""
        return self.net(((x - self.center) / self.scale).clamp(-CLIP, CLIP)).float()

    def logit(self, x: torch.Tensor) -> torch.Tensor:
        out = self.raw(x)
        if self.head == "paper":
            return out.squeeze(-1)
        if self.head == "components":
            return out[:, 0] - torch.logsumexp(out[:, 1:], dim=-1)
        q = torch.softmax(out / self.temperature, dim=-1)
        share = (q / self.shared_weights.clamp_min(1e-6)).min(dim=-1).values.clamp(1e-6, 1 - 1e-6)
        return torch.log(share) - torch.log1p(-share)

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
        """Swap what is called optimal with its alternative.

        The paper's f: f <- 1 - f exactly (sigmoid(-z) = 1 - sigmoid(z): negate the output layer).
        Components: the optimal and the shared suboptimal component trade places.
        """
        last = self.net[-1]
        if self.head == "paper":
            last.weight.neg_()
            last.bias.neg_()
            return
        if self.head == "consensus":
            raise ValueError("a consensus f has no alternative to flip to: π* is what the operators share")
        order = torch.arange(self.outputs)
        order[0], order[1] = 1, 0
        last.weight.copy_(last.weight[order])
        last.bias.copy_(last.bias[order])

    def save(self, directory: str | Path, metadata: dict) -> Path:
        """Write `model.safetensors` and `model.json` into `directory`, each atomically."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta = {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "hidden": list(self.hidden),
            "outputs": self.outputs,
            "head": self.head,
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
        model = cls(
            meta["state_dim"], meta["action_dim"], meta["hidden"], meta.get("outputs", 1), meta.get("head", "paper")
        )
        model.load_state_dict(load_file(str(weights_path)))
        return model.to(device).eval(), meta
