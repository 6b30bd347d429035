"""Shared test settings: one torch thread (two cores here, and determinism), small fast configs."""

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def fast_config():
    """Stage 1 settings sized for seconds; the paper's defaults are exercised by bench/stage1."""
    from hetero_il_ros.core.em import Stage1Config

    return Stage1Config(lr=1e-3, batch_size=500, epochs=30, restarts=2, seed=0)
