"""Stage 1 on synthetic fleets whose optimal and suboptimal densities are known in closed form."""

import dataclasses

import numpy as np
import pytest
import torch

from hetero_il_ros.core.alignment import GroundTruthOracle, decide
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.em import e_step, fit_stage1, train_scoring_model
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage1_config import Stage1Config
from hetero_il_ros.core.synthetic import synthetic_fleet

GENERAL = np.linspace(0.1, 0.9, 6)
LOW = np.linspace(0.05, 0.15, 6)
# Bounds measured on these exact fleets and seeds (see the issue notes), with margin.
MAX_F_ERROR = 0.05
MAX_GENERAL_ERROR = 0.02
MAX_LOW_ERROR_HARD = 0.2  # the paper's E-step is biased upwards here (the paper: 0.03-0.13)
MAX_LOW_ERROR_HYBRID = 0.1


def test_known_alpha_recovers_the_true_posterior(fast_config):
    """Algorithm 3: with alpha given, f converges to P(optimal | s, a) under the prior a' = 0.5."""
    ds, truth, policies = synthetic_fleet(GENERAL, samples=2000, separation=3.0, seed=3)
    model = train_scoring_model(ds, GENERAL, fast_config)
    x, _ = ds.features()
    f = model.score(x)
    posterior = policies.posterior(x[:, : ds.state_dim].astype(float), x[:, ds.state_dim :].astype(float))
    assert np.abs(f - posterior).mean() < MAX_F_ERROR
    # and it separates optimal from suboptimal samples as well as the true posterior does
    labels = np.concatenate(truth.aligned(ds))
    assert ((f > 0.5) == labels).mean() > ((posterior > 0.5) == labels).mean() - 0.02


def test_em_recovers_general_expertise(fast_config):
    ds, truth, _ = synthetic_fleet(GENERAL, samples=1000, separation=6.0, seed=1)
    res = fit_stage1(ds, fast_config, query=GroundTruthOracle(ds, truth))
    assert np.abs(res.alpha - GENERAL).mean() < MAX_GENERAL_ERROR
    assert all(r.accepted for r in res.restarts)


@pytest.mark.parametrize(("e_step", "bound"), [("hard", MAX_LOW_ERROR_HARD), ("hybrid", MAX_LOW_ERROR_HYBRID)])
def test_em_recovers_low_expertise(fast_config, e_step, bound):
    ds, truth, _ = synthetic_fleet(LOW, samples=5000, separation=6.0, seed=1)
    # this fleet sits at the detection limit of the held-out test (t of 0-2 measured), which is
    # not what this test is about: it checks the estimates once a restart is taken
    cfg = dataclasses.replace(fast_config, batch_size=1000, epochs=50, e_step=e_step, min_heldout_t=0.0)
    res = fit_stage1(ds, cfg, query=GroundTruthOracle(ds, truth))
    assert np.abs(res.alpha - LOW).mean() < bound
    assert np.all(np.diff(res.alpha) > 0), f"expertise order lost: {res.alpha}"


def test_inverted_solution_is_flipped_by_the_oracle(fast_config):
    ds, truth, _ = synthetic_fleet(GENERAL, samples=1000, separation=6.0, seed=1)
    res = fit_stage1(ds, fast_config)  # no expert: orientation is whatever EM landed on
    assert res.alignment.status == "not_requested"
    oracle = GroundTruthOracle(ds, truth)
    if np.abs(res.alpha - GENERAL).mean() < np.abs(1 - res.alpha - GENERAL).mean():
        res.apply_alignment(dataclasses.replace(decide([], []), status="flipped"))  # invert it on purpose
    inverted_alpha, inverted_scores = res.alpha.copy(), [s.copy() for s in res.scores]
    queries = res.alignment_queries(ds, 5)
    answers = oracle(queries)
    assert sum(answers) <= 2, "an inverted solution should look wrong to the expert"
    res.apply_alignment(decide(queries, answers))
    assert res.alignment.status == "flipped"
    np.testing.assert_allclose(res.alpha, 1 - inverted_alpha)
    np.testing.assert_allclose(res.scores[0], 1 - inverted_scores[0], atol=1e-6)
    np.testing.assert_allclose(res.model.score(ds.features()[0][:50]), res.scores[0][:50], atol=1e-6)
    assert np.abs(res.alpha - GENERAL).mean() < MAX_GENERAL_ERROR
    # a second look now finds it aligned
    again = res.alignment_queries(ds, 5)
    assert decide(again, oracle(again)).status == "verified"


def test_answers_that_contradict_both_orientations_leave_f_as_it_is():
    from hetero_il_ros.core.alignment import AlignmentQuery

    def ask(*predicted: bool) -> list[AlignmentQuery]:
        return [AlignmentQuery("d", i, np.zeros(1), np.zeros(1), 0.9 if p else 0.1, p) for i, p in enumerate(predicted)]

    five = ask(True, True, True, False, False)
    # a collapsed fit: its "optimal" samples are wrong, its "suboptimal" ones right
    assert decide(five, [False, False, False, True, True]).status == "inconsistent"
    assert not decide(five, [False, False, False, True, True]).flipped
    assert decide(five, [False, False, False, False, False]).status == "flipped"  # inverted: both sides wrong
    assert decide(five, [False, False, True, False, True]).status == "flipped"  # one noisy answer per side
    assert decide(five, [True, True, True, True, True]).status == "verified"
    assert decide(five, [True, True, False, False, True]).status == "verified"  # a tie on one side
    assert decide(ask(True, True, True), [False, False, False]).status == "flipped"  # one side asked: majority


def test_label_checks_do_not_vote_and_estimate_the_precision_of_the_label_called_optimal():
    """Checks drawn at random measure how many samples called optimal truly are, on whichever side
    the orientation vote leaves optimal, each standing for the samples of its label."""
    from hetero_il_ros.core.alignment import AlignmentQuery, reread

    def q(i: int, optimal: bool, represents: float = 0.0) -> AlignmentQuery:
        return AlignmentQuery("d", i, np.zeros(1), np.zeros(1), 0.9 if optimal else 0.1, optimal, represents)

    orientation = [q(0, True), q(1, True), q(2, False), q(3, False)]
    checks = [q(4 + i, True, 100.0) for i in range(5)] + [q(9 + i, False, 300.0) for i in range(5)]
    # the confident samples are right, but 4 of the 5 checks called optimal are failures: the
    # checks contradict each other's label, the confident answers do not, so f stands (verified)
    # and the estimate says how many of its "optimal" samples truly are
    right = decide(orientation + checks, [True] * 4 + [True, False, False, False, False] + [True] * 5)
    assert right.status == "verified" and right.votes == (4, 4)
    assert right.label_precision == (pytest.approx(0.2), 5)
    assert "label checks: about 20% of 5 samples called optimal truly are" in right.describe()
    # with 3 of the 5 confirmed, the label is mostly right
    fair = decide(orientation + checks, [True] * 4 + [True, True, True, False, False] + [True] * 5)
    assert fair.status == "verified" and fair.label_precision == (pytest.approx(0.6), 5)
    # checks wrong on both labels: f is upside down on the samples they stand for, and they outvote
    # the 4 confident answers
    assert decide(orientation + checks, [True] * 4 + [False] * 10).status == "flipped"
    # a careless answer makes the confident ones contradict each other's label; the checks do not
    slip = [q(20, True), q(21, True), q(22, True), q(23, False), q(24, False)]  # 3 and 2, as select_queries asks
    assert decide(slip, [True, False, False, True, True]).status == "inconsistent"  # no checks: as before
    assert decide(slip + checks, [True, False, False, True, True] + [True] * 10).status == "verified"
    # the confident answers and the checks both contradict the labels: inconsistent, f kept
    both = decide(slip + checks, [False, False, False, True, True] + [False] * 5 + [True] * 5)
    assert both.status == "inconsistent" and not both.flipped
    # inverted: the samples called suboptimal become the optimal ones, and 3 of their 5 checks were
    # said wrong as labelled, i.e. truly optimal
    inverted = [False] * 4 + [False, False, False, False, True] + [False, False, False, True, True]
    flipped = decide(orientation + checks, inverted)
    assert flipped.flipped and flipped.label_precision == (pytest.approx(0.6), 5)
    # reread for a fit calling checks 4 (truly optimal), 5 and 9 (failures) optimal and no other:
    # each weighted by the label it was drawn from
    other = [np.full(14, 0.1)]
    other[0][[0, 1, 4, 5, 9]] = 0.9
    again = reread(right, ["d"], other)
    share, n = again.label_precision
    assert n == 3 and share == pytest.approx(100 / (100 + 100 + 300))
    assert decide(orientation, [True] * 4).label_precision is None  # no checks, no estimate
    assert decide(orientation + checks, None).label_precision is None  # nobody answered


def test_select_queries_adds_label_checks_drawn_at_random_from_each_label_after_the_same_orientation_ones():
    from hetero_il_ros.core.alignment import select_queries

    ds, _, _ = synthetic_fleet(GENERAL[:3], samples=400, separation=6.0, seed=4)
    scores = [np.linspace(0, 1, n) for n in ds.sizes]
    plain = select_queries(ds, scores, 6, np.random.default_rng(0))
    checked = select_queries(ds, scores, 6, np.random.default_rng(0), checks=5)
    assert [(x.demonstrator_id, x.index) for x in checked[:6]] == [(x.demonstrator_id, x.index) for x in plain]
    assert not any(x.label_check for x in checked[:6])
    extra = checked[6:]
    assert len(extra) == 10 and all(x.label_check for x in extra)
    called = sum(int((s > 0.5).sum()) for s in scores)
    assert [x.predicted_optimal for x in extra] == [True] * 5 + [False] * 5
    assert {x.represents for x in extra[:5]} == {called / 5}
    assert {x.represents for x in extra[5:]} == {(sum(ds.sizes) - called) / 5}
    assert len({(x.demonstrator_id, x.index) for x in checked}) == 16  # no sample asked twice
    with pytest.raises(ValueError, match="0 to 200"):
        select_queries(ds, scores, 6, np.random.default_rng(0), checks=201)
    with pytest.raises(ValueError, match=r"label_checks must lie in 0\.\.200"):  # before a fit, not after
        Stage1Config(label_checks=201)


def test_contested_samples_are_drawn_where_two_fits_part_and_choose_between_them_without_voting():
    """Only operators whose α̂ the fits put apart get contested samples, each one labelled differently
    by the two; their answers tally per operator which fit was right and leave the orientation vote alone."""
    from hetero_il_ros.core.alignment import RIVAL_MIN_GAP, contested_queries, select_queries

    ds, _, _ = synthetic_fleet(GENERAL[:3], samples=400, separation=6.0, seed=4)
    own = [np.full(n, 0.9) for n in ds.sizes]
    rival = [s.copy() for s in own]
    rival[0][:100] = 0.1  # operator 0: the rival calls 100 of its samples failures, α̂ 1.0 against 0.75
    rival[1][:10] = 0.1  # operator 1: 10 of 400, within the gap
    alpha = lambda scores: np.array([(s > 0.5).mean() for s in scores])  # noqa: E731
    assert abs(alpha(own)[1] - alpha(rival)[1]) <= RIVAL_MIN_GAP
    asked = select_queries(ds, own, 5, np.random.default_rng(0))
    contested = contested_queries(ds, (alpha(own), own), (alpha(rival), rival), np.random.default_rng(0), asked)
    op0 = ds.ids[0]
    assert len(contested) == 5 and {q.demonstrator_id for q in contested} == {op0}
    assert all(q.index < 100 and q.predicted_optimal and rival[0][q.index] < 0.5 for q in contested)
    assert all(q.contested and not q.votes_on_orientation for q in contested)
    assert not {(q.demonstrator_id, q.index) for q in contested} & {(q.demonstrator_id, q.index) for q in asked}
    # every orientation answer right, 4 of 5 contested ones say the rival is: verified, and the tally
    outcome = decide(asked + contested, [True] * len(asked) + [False, False, True, False, False])
    assert outcome.status == "verified" and outcome.votes == (len(asked), len(asked))
    assert outcome.contests() == {op0: (5, 1, 4)}
    assert "5 contested samples of 1 operator)" in outcome.describe()
    # contested answers alone cannot flip f: all "wrong" there, the orientation's right
    assert decide(asked + contested, [True] * len(asked) + [False] * 5).status == "verified"


def test_a_fit_that_calls_every_sample_optimal_gets_its_checks_from_that_label_alone():
    """No sample to check on the empty label: the query holds the other label's checks, and the
    expert's answers judge them (this divided by zero before)."""
    from hetero_il_ros.core.alignment import select_queries

    ds, truth, _ = synthetic_fleet(GENERAL[-3:], samples=400, separation=6.0, seed=4)  # mostly optimal
    scores = [np.full(n, 0.9) for n in ds.sizes]
    queries = select_queries(ds, scores, 5, np.random.default_rng(0), checks=5)
    assert len(queries) == 10 and all(q.predicted_optimal for q in queries)
    assert [q.label_check for q in queries] == [False] * 5 + [True] * 5
    assert {q.represents for q in queries[5:]} == {sum(ds.sizes) / 5}
    outcome = decide(queries, GroundTruthOracle(ds, truth)(queries))
    share, n = outcome.label_precision
    assert outcome.status == "verified" and n == 5 and share == sum(outcome.label_correct[5:]) / 5


def test_a_careless_oracle_gets_the_asked_share_of_answers_wrong_and_a_seed_repeats_them():
    from hetero_il_ros.core.alignment import select_queries

    ds, truth, _ = synthetic_fleet(GENERAL[:3], samples=400, separation=6.0, seed=4)
    scores = [np.linspace(0, 1, n) for n in ds.sizes]
    queries = select_queries(ds, scores, 200, np.random.default_rng(0), checks=200)
    right = GroundTruthOracle(ds, truth)(queries)
    careless = GroundTruthOracle(ds, truth, error=0.2, seed=3)(queries)
    wrong = np.mean([a != b for a, b in zip(right, careless, strict=True)])
    assert 0.15 < wrong < 0.25 and careless == GroundTruthOracle(ds, truth, error=0.2, seed=3)(queries)
    assert GroundTruthOracle(ds, truth, error=1.0)(queries) == [not a for a in right]
    with pytest.raises(ValueError, match="probability"):
        GroundTruthOracle(ds, truth, error=1.5)


def test_homogeneous_fleet_is_refused_with_the_variances(fast_config):
    # the paper's dispersion test alone accepts these restarts (spread left over from the random
    # init); the held-out test refuses them
    ds, _, _ = synthetic_fleet([0.5] * 4, samples=1000, separation=6.0, seed=2)
    with pytest.raises(NotIdentifiableError, match=r"homogeneous.*not identifiable") as err:
        fit_stage1(ds, fast_config)
    assert "restart 0:" in str(err.value) and "restart 1:" in str(err.value)
    assert "held-out gain" in str(err.value)


def test_same_seed_same_result(fast_config):
    ds, _, _ = synthetic_fleet(GENERAL[:3], samples=400, separation=6.0, seed=4)
    cfg = dataclasses.replace(fast_config, epochs=10, holdout=0.0)  # too small a fleet for the held-out test
    a, b = fit_stage1(ds, cfg), fit_stage1(ds, cfg)
    np.testing.assert_array_equal(a.alpha, b.alpha)
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    c = fit_stage1(ds, dataclasses.replace(cfg, seed=1))
    assert not np.array_equal(a.restarts[0].alpha_init, c.restarts[0].alpha_init)


def test_cached_restarts_are_reused_not_retrained(fast_config, tmp_path):
    ds, _, _ = synthetic_fleet(GENERAL[:3], samples=400, separation=6.0, seed=4)
    cfg = dataclasses.replace(fast_config, epochs=10, holdout=0.0)
    events = []
    first = fit_stage1(ds, cfg, progress=events.append, cache_dir=tmp_path)
    assert len(events) == cfg.restarts * cfg.epochs and events[-1].eta_s == pytest.approx(0, abs=1e-6)
    events.clear()
    second = fit_stage1(ds, cfg, progress=events.append, cache_dir=tmp_path)
    assert events == []
    np.testing.assert_array_equal(first.alpha, second.alpha)
    # other settings do not pick up those restarts
    third = fit_stage1(ds, dataclasses.replace(cfg, lr=5e-4), progress=events.append, cache_dir=tmp_path)
    assert len(events) == cfg.restarts * cfg.epochs and not np.array_equal(third.alpha, first.alpha)


def test_e_steps_on_crafted_scores():
    scores = [np.array([0.9, 0.8, 0.2, 0.1]), np.array([0.6, 0.4, 0.4, 0.4])]
    np.testing.assert_allclose(e_step(scores, np.array([0.5, 0.5]), "hard"), [0.5, 0.25])
    np.testing.assert_allclose(e_step(scores, np.array([0.5, 0.5]), "soft"), [0.5, 0.45])
    # posterior: scores already are posteriors under prior 0.5, so alpha = 0.5 is a fixed point of
    # the first demonstrator's symmetric scores
    np.testing.assert_allclose(e_step(scores[:1], np.array([0.3]), "posterior"), [0.5], atol=1e-6)


def test_saved_model_scores_identically(fast_config, tmp_path):
    ds, _, _ = synthetic_fleet(GENERAL[:3], samples=300, separation=6.0, seed=5)
    res = fit_stage1(ds, dataclasses.replace(fast_config, epochs=5, restarts=1, holdout=0.0))
    res.model.save(tmp_path / "m", res.metadata())
    loaded, meta = ScoringModel.load(tmp_path / "m")
    x, _ = ds.features()
    np.testing.assert_array_equal(loaded.score(x), res.model.score(x))
    assert meta["alpha"] == res.alpha.tolist() and meta["demonstrators"] == ds.ids
    with pytest.raises(FileNotFoundError, match="model.json is missing"):
        ScoringModel.load(tmp_path / "nowhere")


def test_pooling_over_episodes_recovers_expertise_where_single_samples_are_ambiguous(fast_config):
    """Policies that overlap (per-sample accuracy ~0.8) but act for whole episodes: pooling fixes α."""
    ds, truth, _ = synthetic_fleet(GENERAL, samples=1000, separation=1.5, seed=2, episode_length=50)
    true_alpha, labels = truth.realised_alphas(ds), np.concatenate(truth.aligned(ds))
    oracle = GroundTruthOracle(ds, truth)
    alone = fit_stage1(ds, dataclasses.replace(fast_config, pool="sample"), query=oracle)
    pooled = fit_stage1(ds, dataclasses.replace(fast_config, pool="episode"), query=oracle)
    assert not alone.pooled and alone.homogeneity > 0.05 and "pool = episode" in alone.pooling_advice()
    assert pooled.pooled and pooled.metadata()["pooled"]
    err_alone, err_pooled = np.abs(alone.alpha - true_alpha).mean(), np.abs(pooled.alpha - true_alpha).mean()
    assert err_alone > 0.03, f"this fleet should be hard sample by sample, error {err_alone}"
    assert err_pooled < 0.01 and err_pooled < err_alone / 5
    assert ((np.concatenate(pooled.scores) > 0.5) == labels).mean() > 0.99
    # every sample of an episode carries its episode's score, and f still scores single pairs
    for demo, s in zip(ds, pooled.scores, strict=True):
        for e in np.unique(demo.episodes)[:3]:
            assert np.ptp(s[demo.episodes == e]) < 1e-6
    x, _ = ds.features()
    assert np.ptp(pooled.model.score(x[:50])) > 1e-3
    assert pooled.homogeneity > 0.05 and pooled.pooling_advice() is None


def test_pooling_needs_no_episodes_to_run(fast_config):
    """A fleet without episode numbers is scored sample by sample whatever `pool` says, and says so."""
    ds, _, _ = synthetic_fleet(GENERAL, samples=600, separation=6.0, seed=1)
    res = fit_stage1(ds, dataclasses.replace(fast_config, pool="episode", restarts=1))
    assert not ds.has_episodes and not res.pooled and res.homogeneity is None and res.pooling_advice() is None


def test_episodes_that_mix_skill_are_detected_and_the_user_told_to_score_samples_apart(fast_config):
    """Labels drawn per sample, episodes numbered anyway: the evidence says so, whatever the pool."""
    ds, truth, _ = synthetic_fleet(GENERAL, samples=1000, separation=6.0, seed=2)
    ds = FleetDataset.from_arrays(
        {d.demonstrator_id: (d.states, d.actions) for d in ds}, episodes={i: np.arange(1000) // 50 for i in ds.ids}
    )
    oracle = GroundTruthOracle(ds, truth)
    pooled = fit_stage1(ds, dataclasses.replace(fast_config, pool="episode"), query=oracle)
    alone = fit_stage1(ds, dataclasses.replace(fast_config, pool="sample"), query=oracle)
    assert pooled.homogeneity < 0 and "rerun with model = mixture" in pooled.pooling_advice()
    assert alone.homogeneity < -0.5 and alone.pooling_advice() is None
    assert np.abs(alone.alpha - GENERAL).mean() < MAX_GENERAL_ERROR  # the per-sample model is the right one here
