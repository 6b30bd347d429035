"""Intervals and the trust verdict of a Stage 1 result (core/trust.py)."""

import dataclasses
import json
import math

import numpy as np
import pytest

from hetero_il_ros.core.alignment import GroundTruthOracle
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.synthetic import synthetic_fleet
from hetero_il_ros.core.trust import (
    ALL_OR_NOTHING,
    MAX_WIDTH,
    MIN_SAMPLES,
    NONE_FAILS,
    assess,
    bootstrap_intervals,
    common_range,
    expanded_level,
    t_central,
)
from hetero_il_ros.tables import verdict_line


def test_bootstrap_intervals_cover_the_mean_at_their_nominal_rate():
    rng = np.random.default_rng(0)
    hits, trials = 0, 200
    for _ in range(trials):
        episodes = np.repeat(np.arange(40), 25)
        skill = np.repeat(rng.random(40) < 0.3, 25).astype(float)  # whole episodes good or not
        low, high = bootstrap_intervals([skill], [episodes], seed=int(rng.integers(1 << 30)))
        hits += low[0] <= 0.3 <= high[0]
    assert 0.82 <= hits / trials <= 0.97  # nominal 0.9


def test_with_few_episodes_the_expanded_percentiles_hold_the_nominal_rate_the_plain_ones_miss():
    """5 episodes (a HalfCheetah operator of 5000 samples), each good on its own share of steps."""
    rng = np.random.default_rng(1)
    hits = {True: 0, False: 0}
    trials = 400
    episodes = np.repeat(np.arange(5), 200)
    for _ in range(trials):
        skill = np.repeat(np.clip(rng.normal(0.7, 0.15, 5), 0, 1), 200)
        seed = int(rng.integers(1 << 30))
        for expanded in hits:
            low, high = bootstrap_intervals([skill], [episodes], seed=seed, expanded=expanded)
            hits[expanded] += low[0] <= 0.7 <= high[0]
    assert hits[True] / trials >= 0.84 and hits[False] / trials <= 0.82  # nominal 0.9


def test_episodes_all_at_one_end_get_the_exact_binomial_interval_not_a_point():
    """5 episodes all scored π*'s: every resample is all-good, so the percentiles would close onto 1;
    the interval is Clopper-Pearson's for 5 of 5 instead, and holds a skill of 0.6 whenever its 5
    episodes all came out good by chance, which the point [1, 1] never does."""
    episodes = np.repeat(np.arange(5), 300)
    (low,), (high,) = bootstrap_intervals([np.ones(1500)], [episodes])
    assert (low, high) == (pytest.approx(0.05**0.2), 1.0)
    (low,), (high,) = bootstrap_intervals([np.zeros(1500)], [episodes])
    assert (low, high) == (0.0, pytest.approx(1 - 0.05**0.2))
    (low,), _ = bootstrap_intervals([np.ones(1000)], [None])  # single samples: next to a point
    assert low == pytest.approx(0.05**0.001)
    rng = np.random.default_rng(3)
    held = []
    for _ in range(2000):  # an operator good in 60 % of its episodes, and 5 of 5 good by chance
        good = rng.random(5) < 0.6
        if good.all():
            (low,), (high,) = bootstrap_intervals([np.repeat(good, 300).astype(float)], [episodes])
            held.append(low <= 0.6 <= high)
    assert len(held) > 100 and np.mean(held) == 1.0


def test_the_expanded_level_is_student_s_t_widened_and_nominal_for_many_groups():
    assert t_central(2.1318, 4) == pytest.approx(0.9, abs=1e-4)  # t_{0.95} with 4 and 9 degrees of freedom
    assert t_central(1.8331, 9) == pytest.approx(0.9, abs=1e-4)
    assert expanded_level(5) == pytest.approx(math.erf(math.sqrt(5 / 4) * 2.13185 / math.sqrt(2)), abs=1e-4)
    assert expanded_level(1) == 0.9 and expanded_level(100_000) == pytest.approx(0.9, abs=1e-4)
    levels = [expanded_level(n) for n in (2, 3, 5, 10, 40, 999, 1001)]
    assert levels == sorted(levels, reverse=True) and levels[-1] > 0.9


def test_episodes_widen_the_interval_over_samples_alone():
    episodes = np.repeat(np.arange(20), 50)
    skill = np.repeat(np.arange(20) % 3 == 0, 50).astype(float)
    by_episode = bootstrap_intervals([skill], [episodes])
    by_sample = bootstrap_intervals([skill], [None])
    assert by_episode[1][0] - by_episode[0][0] > 3 * (by_sample[1][0] - by_sample[0][0])


def test_a_clear_fleet_is_trusted_and_its_intervals_hold_the_truth():
    dataset, truth, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    res = fit_stage1(dataset, Stage1Config(lr=1e-3, epochs=20, restarts=3, n_queries=0, pool="sample"))
    verdict = assess(res, dataset)
    realised = truth.realised_alphas(dataset)
    assert verdict.trusted, verdict.reasons
    assert np.all(verdict.low <= realised) and np.all(realised <= verdict.high)
    assert np.all(verdict.high - verdict.low < 0.1)


def test_a_fit_that_calls_every_operator_all_or_nothing_is_untrusted():
    """α̂ 0 or 1 for every operator, as the paper's model gave a lapsing Swimmer fleet whose truth was
    0.10-0.89: the same clear fleet's fit is trusted with its own α̂ and untrusted with those."""
    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    res = fit_stage1(dataset, Stage1Config(lr=1e-3, epochs=20, restarts=3, n_queries=0, pool="sample"))
    assert assess(res, dataset).trusted
    for alpha in ([0.0, 1.0, 1.0], [0.004, 0.0, 0.995]):
        verdict = assess(dataclasses.replace(res, alpha=np.array(alpha)), dataset)
        assert not verdict.trusted
        assert [r for r in verdict.reasons if r.startswith(f"every operator's α̂ is 0 or 1 (within {ALL_OR_NOTHING})")]
    nearly = assess(dataclasses.replace(res, alpha=np.array([0.0, 0.95, 1.0])), dataset)
    assert not [r for r in nearly.reasons if r.startswith("every operator's α̂ is 0 or 1")]


def test_a_fit_that_calls_next_to_nothing_a_failure_is_untrusted():
    """Every α̂ at least NONE_FAILS, as the consensus model gave a small whole-episode Walker2d fleet
    whose truth was 0.10-0.90 (trusted then, by 4 lucky label checks of 5): the clear fleet's fit with
    those α̂ is untrusted, once; all at 1 is the all-or-nothing reason alone; one at 0.9 is neither."""
    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    res = fit_stage1(dataset, Stage1Config(lr=1e-3, epochs=20, restarts=3, n_queries=0, pool="sample"))
    none = f"every operator's α̂ is at least {NONE_FAILS:g}: next to nothing in the fleet is called a failure"
    verdict = assess(dataclasses.replace(res, alpha=np.array([1.0, 0.976, 1.0])), dataset)
    assert not verdict.trusted and [r for r in verdict.reasons if r.startswith(none)], verdict.reasons
    ones = assess(dataclasses.replace(res, alpha=np.ones(3)), dataset)
    assert not [r for r in ones.reasons if r.startswith(none)]
    assert [r for r in ones.reasons if r.startswith("every operator's α̂ is 0 or 1")]
    high = assess(dataclasses.replace(res, alpha=np.array([0.9, 0.97, 1.0])), dataset)
    assert not [r for r in high.reasons if r.startswith(("every operator's α̂ is at least", "every operator's α̂ is 0"))]


def test_an_expert_who_rejects_most_samples_drawn_from_those_called_optimal_makes_the_fit_untrusted():
    """The clear fleet's fit, right side up by its confident samples: trusted when the expert
    confirms the label checks (the ground truth), untrusted when 3 of the 5 called optimal are
    failures to the expert, as on the Swimmer fleets whose f called 36-63 % of π_sub optimal."""
    dataset, truth, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    config = Stage1Config(lr=1e-3, epochs=20, restarts=3, pool="sample")
    oracle = GroundTruthOracle(dataset, truth)
    honest = fit_stage1(dataset, config, query=oracle)
    assert honest.alignment.label_precision[1] == 5 and honest.alignment.label_precision[0] >= 0.8
    assert assess(honest, dataset).trusted

    def rejecting(queries):
        answers, rejected = list(oracle(queries)), 0
        for i, q in enumerate(queries):
            if q.label_check and q.predicted_optimal and rejected < 3:
                answers[i], rejected = False, rejected + 1
        return answers

    doubted = fit_stage1(dataset, config, query=rejecting)
    assert doubted.alignment.status == "verified" and doubted.alignment.label_precision == (pytest.approx(0.4), 5)
    np.testing.assert_array_equal(doubted.alpha, honest.alpha)  # the answers change the verdict, not the fit
    verdict = assess(doubted, dataset)
    assert not verdict.trusted
    assert verdict.reasons == (
        "of 5 samples drawn at random from those called optimal, the expert judged about 40% truly optimal "
        "(fewer than 50%): f calls many failures optimal, so α̂ overstates the operators who fail that way; "
        "check the answers, ask more label checks (--label-checks), or score with --model mixture or "
        "--model consensus",
    )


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


def test_a_wide_interval_from_few_whole_episodes_says_to_record_more_of_them():
    """Operators of 10 whole episodes each: α̂ can be right, but the skill they sample is not pinned
    down, and the verdict says which operator and what to record."""
    from test_components import per_operator_fleet

    dataset, _ = per_operator_fleet([0.2, 0.5, 0.8], samples=1000, episode_length=100)
    res = fit_stage1(dataset, Stage1Config(model="consensus", lr=1e-3, epochs=20, n_queries=0))
    verdict = assess(res, dataset)
    wide = [r for r in verdict.reasons if "too wide to act on" in r]
    assert len(wide) == 1 and not verdict.trusted  # one reason names every operator it concerns
    too_wide = [i for i, w in zip(dataset.ids, verdict.high - verdict.low, strict=True) if w > MAX_WIDTH]
    assert too_wide
    for i, demo in enumerate(dataset.ids):  # each too-wide operator with its interval and episode count; no other
        entry = f"{demo!r} ({verdict.low[i]:.2f}-{verdict.high[i]:.2f}; 10 episodes)"
        assert (entry in wide[0]) == (demo in too_wide)
    assert wide[0].endswith("recorded too few episodes to pin their skill down; record more episodes of them")


def test_the_episode_note_counts_episodes_by_their_samples():
    """134 episodes, 4 of them long: the α that the bootstrap resamples rests on those 4, and the note
    says so rather than calling 134 episodes too few."""
    from hetero_il_ros.core.trust import episode_note

    uneven = np.repeat(np.arange(134), [900] * 4 + [20] * 130)
    assert episode_note(uneven, MAX_WIDTH + 0.1) == "134 episodes, about 12 episodes' worth of samples"
    assert episode_note(np.repeat(np.arange(10), 100), MAX_WIDTH + 0.1) == "10 episodes"
    assert episode_note(uneven, MAX_WIDTH - 0.01) == ""  # the bootstrap alone is narrow: not the episodes' doing
    assert episode_note(None, MAX_WIDTH + 0.1) == ""  # no episodes known


def test_behaviour_only_two_operators_share_is_not_vouched_for_as_pi_star():
    """Two operators share π*, two never show it. To the consensus model, π* is what operators have
    in common, and two operators who fail alike (the same early checkpoint) would record exactly this
    fleet, so the verdict cannot vouch for which it is; with three sharing π* that reason goes."""
    from test_components import FAST, per_operator_fleet

    two, _ = per_operator_fleet([0.0, 0.0, 0.7, 0.7], samples=1000)
    res = fit_stage1(two, Stage1Config(model="consensus", **FAST))
    assert res.alpha[2:].min() > 0.5 > 0.02 > res.alpha[:2].max()  # it found the two sharers
    verdict = assess(res, two)
    sharing = [r for r in verdict.reasons if "share the behaviour called optimal" in r]
    assert not verdict.trusted and sharing == [
        "only 2 operators ('op_2' and 'op_3') share the behaviour called optimal (α̂ >= 0.02): the consensus "
        "model takes π* for what operators have in common, and a failure two operators share (the same early "
        "checkpoint, say) looks the same to it; record known-good demonstrations or ask more alignment queries"
    ]
    three, _ = per_operator_fleet([0.0, 0.5, 0.7, 0.7], samples=1000)
    fit = fit_stage1(three, Stage1Config(model="consensus", **FAST))
    assert not any("share the behaviour called optimal" in r for r in assess(fit, three).reasons)


def test_a_mixture_fit_is_untrusted_even_when_it_is_right_and_its_intervals_widen_for_the_models_error(tmp_path):
    """The mixture model errs on lapsing fleets in a way its resampling does not show: a right fit still
    says so, in words that do not contradict a fit whose intervals are also too wide to act on, and its
    intervals are those of the three sources widened by MIXTURE_MARGIN on each side (clipped to [0, 1]),
    recorded in trust.json; the other models' are not widened."""
    from test_mixture import FAST, lapsing_fleet

    from hetero_il_ros.core.trust import MIXTURE_INTERVALS, MIXTURE_MARGIN
    from hetero_il_ros.run_output import read_trust, trust_document

    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6])
    res = fit_stage1(dataset, Stage1Config(model="mixture", **FAST))
    realised = np.array([truth[i].mean() for i in dataset.ids])
    assert np.abs(res.alpha - realised).mean() < 0.05  # right, as test_mixture measures it
    verdict = assess(res, dataset)
    assert not verdict.trusted and MIXTURE_INTERVALS in verdict.reasons
    assert f"widened by {MIXTURE_MARGIN:g} on each side" in MIXTURE_INTERVALS and "narrow" not in MIXTURE_INTERVALS
    unwidened = assess(dataclasses.replace(res, config=dataclasses.replace(res.config, model="components")), dataset)
    assert unwidened.margin == 0.0 and verdict.margin == MIXTURE_MARGIN == 0.05
    np.testing.assert_allclose(verdict.low, np.clip(unwidened.low - MIXTURE_MARGIN, 0, 1))
    np.testing.assert_allclose(verdict.high, np.clip(unwidened.high + MIXTURE_MARGIN, 0, 1))
    assert np.all(verdict.low <= realised) and np.all(realised <= verdict.high)
    path = tmp_path / "trust.json"
    path.write_text(json.dumps(trust_document(res, verdict)))
    assert read_trust(path, res.ids)[0].margin == MIXTURE_MARGIN
    consensus = fit_stage1(dataset, Stage1Config(model="consensus", **FAST))
    judged = assess(consensus, dataset)
    assert MIXTURE_INTERVALS not in judged.reasons and judged.margin == 0.0  # the other models as before


def test_equally_skilled_operators_get_their_alpha_with_a_caution_that_their_order_is_not_supported():
    """Four operators at α 0.5, each failing its own way: the consensus model estimates them, and one
    value lies inside every interval, so the order of their α̂ is noise. The caution says so without
    failing the verdict, and goes where some two operators' intervals are apart."""
    from test_components import FAST, per_operator_fleet

    equal, _ = per_operator_fleet([0.5, 0.5, 0.5, 0.5], samples=1000)
    res = fit_stage1(equal, Stage1Config(model="consensus", **FAST))
    verdict = assess(res, equal)
    assert np.abs(res.alpha - 0.5).max() < 0.15, res.alpha
    low, high = verdict.low.max(), verdict.high.min()
    assert low <= 0.5 <= high
    assert verdict.cautions == (
        f"every operator's 90% interval holds {low:.2f}-{high:.2f}: these recordings do not tell the 4 operators' "
        "expertise apart, so their order by α̂ is not supported (each α̂ stands within its interval); more "
        "episodes of each narrow the intervals, and operators equally skilled stay together",
    )
    assert verdict.summary()["cautions"] == list(verdict.cautions)
    shown = verdict_line(verdict.trusted, verdict.reasons, verdict.cautions).splitlines()  # the verdict stays last
    assert shown == [f"CAUTION: {verdict.cautions[0]}", verdict_line(verdict.trusted, verdict.reasons)]
    assert not any("apart" in r for r in verdict.reasons)  # a caution, not a reason to distrust α̂
    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=2, separation=3.0)
    clear = fit_stage1(dataset, Stage1Config(lr=1e-3, epochs=20, restarts=3, n_queries=0, pool="sample"))
    assert assess(clear, dataset).cautions == ()


def test_common_range_is_what_every_interval_holds():
    assert common_range(np.array([0.1, 0.3, 0.2]), np.array([0.5, 0.6, 0.4])) == (0.3, 0.4)
    assert common_range(np.array([0.1, 0.45]), np.array([0.4, 0.6])) is None  # two intervals apart
    assert common_range(np.array([0.1]), np.array([0.9])) is None  # one operator has no order to doubt
