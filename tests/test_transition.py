import numpy as np
import pytest
import torch

from hetero_il_ros.core.transition import surrogate_loss, transition


def closed_form(x, alpha, mu, ap):
    num = mu[None, :] * ((alpha[None, :] - ap) * x[:, None] + ap * (1 - alpha[None, :]))
    return num / num.sum(axis=1, keepdims=True)


@pytest.mark.parametrize("ap", [0.5, 0.3])
def test_transition_matches_eq5(ap):
    rng = np.random.default_rng(0)
    alpha, mu, x = rng.uniform(0.05, 0.95, 6), rng.dirichlet(np.ones(6)), rng.uniform(0, 1, 200)
    got = transition(torch.tensor(x), torch.tensor(alpha), torch.tensor(mu), ap).numpy()
    np.testing.assert_allclose(got, closed_form(x, alpha, mu, ap), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-12)


def test_transition_is_injective_on_unit_interval():
    alpha = torch.tensor([0.1, 0.4, 0.9], dtype=torch.float64)
    mu = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64)
    x = torch.linspace(0, 1, 2001, dtype=torch.float64)
    t = transition(x, alpha, mu).numpy()
    # each component is linear-fractional in x, hence monotone: strictly for the most and least expert
    assert np.all(np.diff(t[:, 2]) > 0) and np.all(np.diff(t[:, 0]) < 0)
    dist = np.linalg.norm(t[:, None, :] - t[None, :, :], axis=2) + np.eye(len(x))
    assert dist.min() > 0


def test_homogeneous_expertise_makes_t_constant():
    """The identifiability condition: equal alphas carry no information about x."""
    t = transition(torch.linspace(0, 1, 11), torch.full((4,), 0.3), torch.full((4,), 0.25)).numpy()
    np.testing.assert_allclose(t, 0.25, atol=1e-6)


def test_surrogate_loss_is_finite_at_extreme_alpha_and_scores():
    alpha = torch.tensor([0.0, 1.0, 0.5])
    x = torch.tensor([0.0, 1.0, 0.5, 1.0])
    loss = surrogate_loss(x, torch.tensor([0, 1, 2, 0]), alpha, torch.full((3,), 1 / 3))
    assert torch.isfinite(loss)
