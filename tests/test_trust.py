"""Intervals and the trust verdict of a Stage 1 result (core/trust.py)."""

import numpy as np

from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.synthetic import synthetic_fleet
from hetero_il_ros.core.trust import MIN_SAMPLES, assess, label_intervals


def test_label_intervals_hold_the_realised_fraction_at_their_nominal_rate():
    """Scores that are the true probabilities of whole episodes (one coin per episode): the realised
    fraction falls inside the interval about 90 % of the time (the bound is exact for whole-episode coins)."""
    rng = np.random.default_rng(0)
    hits, trials = 0, 400
    episodes = np.repeat(np.arange(40), 25)
    for _ in range(trials):
        p = np.repeat(rng.beta(0.5, 0.5, size=40), 25)  # many episodes sure, some not
        realised = (np.repeat(rng.random(40), 25) < p).mean()
        low, high = label_intervals([p], [p], [episodes])
        hits += low[0] <= realised <= high[0]
    assert 0.85 <= hits / trials <= 0.95


def test_sure_labels_give_a_narrow_interval_however_few_the_episodes_and_shared_doubt_widens_it():
    episodes = np.repeat(np.arange(8), 500)
    sure = np.repeat(np.arange(8) % 3 == 0, 500) * 0.998 + 0.001  # 8 whole episodes, each labelled surely
    low, high = label_intervals([sure], [sure], [episodes])
    assert high[0] - low[0] < 0.05
    unsure = np.full(4000, 0.5)
    apart = label_intervals([unsure], [unsure], [None])
    together = label_intervals([unsure], [unsure], [episodes])
    assert together[1][0] - together[0][0] > 10 * (apart[1][0] - apart[0][0])


def test_a_clear_fleet_is_trusted_and_its_intervals_hold_the_truth():
    dataset, truth, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    res = fit_stage1(dataset, Stage1Config(lr=1e-3, epochs=20, restarts=3, n_queries=0, pool="sample"))
    verdict = assess(res, dataset)
    realised = truth.realised_alphas(dataset)
    assert verdict.trusted, verdict.reasons
    assert np.all(verdict.low <= realised) and np.all(realised <= verdict.high)
    assert np.all(verdict.high - verdict.low < 0.1)


def test_a_tiny_operator_makes_the_result_untrusted_and_says_who():
    dataset, _, _ = synthetic_fleet([0.2, 0.8], samples=MIN_SAMPLES - 50, seed=3, separation=3.0)
    res = fit_stage1(dataset, Stage1Config(lr=1e-3, epochs=10, restarts=2, n_queries=0, pool="sample"))
    verdict = assess(res, dataset)
    assert not verdict.trusted
    assert any("'demo_0' has only 150 samples" in r for r in verdict.reasons)


def test_a_fleet_that_holds_almost_no_optimal_behaviour_is_untrusted_and_says_so():
    """One operator optimal at a tenth of its episodes, the rest never: whatever the model calls
    optimal is a sliver of the fleet, and the verdict says the recordings may hold nobody's π*."""
    from test_components import per_operator_fleet

    dataset, _ = per_operator_fleet([0.0, 0.0, 0.0, 0.1], samples=2000)
    res = fit_stage1(dataset, Stage1Config(model="consensus", lr=1e-3, epochs=20, restarts=2, n_queries=0))
    verdict = assess(res, dataset)
    share = float(np.dot(res.alpha, dataset.sizes) / dataset.sizes.sum())
    assert share < 0.05
    assert not verdict.trusted
    assert any(f"only {share:.1%} of the fleet's samples are called optimal" in r for r in verdict.reasons)
    # a fleet whose operators are optimal at 20-80 % of their steps is not
    clear, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    fit = fit_stage1(clear, Stage1Config(lr=1e-3, epochs=20, restarts=3, n_queries=0, pool="sample"))
    assert not any("called optimal" in r for r in assess(fit, clear).reasons)
