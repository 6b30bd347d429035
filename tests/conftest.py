"""Shared test settings: one torch thread (two cores here, and determinism), small fast configs."""

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def fast_config():
    """The paper's model (Algorithm 1) sized for seconds; its defaults are exercised by bench/stage1, and
    the other models (consensus, auto) by their own tests."""
    from hetero_il_ros.core.em import Stage1Config

    return Stage1Config(model="paper", lr=1e-3, batch_size=500, epochs=30, restarts=2, seed=0)
