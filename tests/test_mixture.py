"""The mixture model (core/mixture.py): expertise of operators whose skill lapses inside episodes, in
states their own failures led them into."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from hetero_il_ros.core.alignment import (
    CONTESTED_PER_OPERATOR,
    RIVAL_MIN_GAP,
    AlignmentStatus,
    GroundTruthOracle,
    decide,
)
from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.stage1_base import Rival
from hetero_il_ros.core.stage1_mixture import heldout_episodes

FAST = dict(lr=1e-3, epochs=30, batch_size=500, n_queries=0, workers=1)


def lapsing_fleet(alphas, samples=2000, episode_length=100, run=20, optimal_anywhere=True, seed=0):
    """Operator i visits its own region of states (s ~ N(c_i, I), the regions overlapping: a state says
    much about who recorded it). π*: a = A s; operator i's own failure: a = B_i s + b_i. Skill is a two-state
    chain inside each episode, good runs `run` steps long on average, good a fraction α_i of steps.
    `optimal_anywhere=False`: nobody is ever optimal, every operator has only its own failure."""
    rng = np.random.default_rng(seed)
    s_dim, a_dim, noise = 4, 2, 0.1
    gain_opt = rng.normal(size=(a_dim, s_dim))
    arrays, episodes, truth = {}, {}, {}
    for i, alpha in enumerate(alphas):
        center = rng.normal(size=s_dim)
        gain_bad, offset_bad = gain_opt + rng.normal(size=(a_dim, s_dim)), 2.0 * rng.normal(size=a_dim)
        leave_good = 1.0 / run
        leave_bad = leave_good * alpha / (1 - alpha)  # stationary P(good) = alpha
        good = np.empty(samples, bool)
        for t in range(samples):
            if t % episode_length == 0:
                good[t] = rng.random() < alpha
            else:
                stay = 1 - (leave_good if good[t - 1] else leave_bad)
                good[t] = good[t - 1] if rng.random() < stay else not good[t - 1]
        good &= optimal_anywhere
        states = center + rng.normal(size=(samples, s_dim))
        mean = np.where(good[:, None], states @ gain_opt.T, states @ gain_bad.T + offset_bad)
        arrays[f"op_{i}"] = (states, mean + noise * rng.normal(size=(samples, a_dim)))
        episodes[f"op_{i}"] = np.arange(samples) // episode_length
        truth[f"op_{i}"] = good
    return FleetDataset.from_arrays(arrays, episodes=episodes), truth


def test_an_operators_shared_mean_comes_from_the_head_that_judges_it_and_is_what_it_is_scored_by():
    """With two heads operator 0 trains head 0 and is judged by head 1, operator 1 the other way round;
    with one head judging and training are the same; the shared log-likelihood is the Gaussian's
    around that mean (normalised units, constants dropped)."""
    import torch

    from hetero_il_ros.core.mixture import MixturePolicy

    torch.manual_seed(0)
    s, a = torch.randn(6, 4), torch.randn(6, 2)
    zero, one = torch.zeros(6, dtype=torch.long), torch.ones(6, dtype=torch.long)
    policy = MixturePolicy(4, 2, 3, (8,), folds=2)
    policy.set_normalisation(3 * np.random.default_rng(0).normal(size=(50, 4)), np.ones((50, 2)) + np.eye(50, 2))
    with torch.no_grad():
        policy.shared_log_std.copy_(torch.tensor([[0.1, 0.2], [0.5, -0.3]]))
        assert torch.equal(policy.shared_mean(s, zero), policy.shared_mean(s, one, judge=False))
        assert not torch.allclose(policy.shared_mean(s, zero), policy.shared_mean(s, one))
        shared, _ = policy.log_likelihoods(s, a, zero)
        mu = (policy.shared_mean(s, zero) - policy.a_center) / policy.a_scale
        log_std = policy.shared_log_std[1]
        expected = (-0.5 * (((a - policy.a_center) / policy.a_scale - mu) / log_std.exp()) ** 2 - log_std).sum(-1)
        torch.testing.assert_close(shared, expected)
        single = MixturePolicy(4, 2, 3, (8,))
        assert torch.equal(single.shared_mean(s, zero), single.shared_mean(s, 2 * one, judge=False))


def agreeing_with(fit):
    """An expert whose "optimal" is whatever `fit` calls optimal (a QueryCallback)."""
    row = {d: k for k, d in enumerate(fit.ids)}

    def answer(queries):
        return [bool(fit.scores[row[q.demonstrator_id]][q.index] > 0.5) == q.predicted_optimal for q in queries]

    return answer


def test_the_mixture_recovers_lapsing_expertise_where_the_classifier_of_who_recorded_fails():
    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6])
    realised = np.array([truth[i].mean() for i in dataset.ids])
    res = fit_stage1(dataset, Stage1Config(model="mixture", **FAST))
    assert np.abs(res.alpha - realised).mean() < 0.05
    assert list(np.argsort(res.alpha)) == list(np.argsort(realised))
    labels = np.concatenate([truth[i] for i in dataset.ids])
    assert ((np.concatenate(res.scores) > 0.5) == labels).mean() > 0.9
    assert res.pooled and res.timing["persistence"] > 0.5  # the chain found the runs of skill
    # f scores a single pair without its operator: π*'s actions high, the failures low
    x, _ = dataset.features()
    f = res.model.score(x)
    assert f[labels].mean() > 0.8 and f[~labels].mean() < 0.2
    # the classifier of who recorded a sample tells the operators apart by their states alone
    consensus = fit_stage1(dataset, Stage1Config(model="consensus", restarts=2, **FAST))
    assert np.abs(consensus.alpha - realised).mean() > 0.2


def test_a_fleet_where_nobody_shares_a_behaviour_is_refused():
    dataset, _ = lapsing_fleet([0.3, 0.5, 0.7], optimal_anywhere=False)
    with pytest.raises(NotIdentifiableError, match="held-out gain"):
        fit_stage1(dataset, Stage1Config(model="mixture", **FAST))


def test_held_out_rows_are_whole_episodes_and_samples_without_them():
    dataset, _ = lapsing_fleet([0.3, 0.7], samples=2000, episode_length=100)
    mask = heldout_episodes(dataset, Stage1Config(holdout=0.1))
    for d, m in zip(dataset, np.split(mask, np.cumsum(dataset.sizes)[:-1]), strict=True):
        assert m.sum() == 200  # 2 of 20 episodes
        held = np.unique(d.episodes[m])
        assert np.isin(d.episodes, held).sum() == m.sum()  # every sample of a held-out episode
    bare = FleetDataset.from_arrays({i: (d.states, d.actions) for i, d in zip(dataset.ids, dataset, strict=True)})
    assert heldout_episodes(bare, Stage1Config(holdout=0.1)).sum() == 400


def test_score_with_the_mixture_model_from_bags_writes_its_expertise_intervals_and_verdict(tmp_path, capsys):
    """The command line on a recorded fleet: the model is named in the run, and each α̂ has an interval."""
    import json

    from hetero_il_ros.bag_io.writer import DemoBagWriter
    from hetero_il_ros.cli import main

    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6], samples=1500)
    fleet = tmp_path / "fleet"
    for d in dataset:
        with DemoBagWriter(fleet / d.demonstrator_id, d.demonstrator_id) as w:
            for i in range(len(d)):
                w.write(int(d.episodes[i]), i % 100, 1_000_000_000 + i * 8_000_000, d.states[i], d.actions[i])
    args = ["score", "--fleet", str(fleet), "--model", "mixture", "--epochs", "30", "--lr", "1e-3"]
    code = main([*args, "--batch-size", "500", "--queries", "0", "--out", str(tmp_path / "run"), "--accept-untrusted"])
    assert code == 0, capsys.readouterr().err
    run = tmp_path / "run"
    meta = json.loads((run / "model" / "model.json").read_text())
    assert meta["model"] == "mixture" and len(meta["restarts"]) == 2
    alpha = json.loads((run / "expertise.json").read_text())["alpha"]
    realised = {i: float(truth[i].mean()) for i in dataset.ids}
    assert np.mean([abs(alpha[i] - realised[i]) for i in dataset.ids]) < 0.05
    intervals = json.loads((run / "trust.json").read_text())["intervals"]
    assert all(lo <= alpha[i] <= hi for i, (lo, hi) in intervals.items())
    assert "model mixture: restarts accepted 2/2" in capsys.readouterr().out


def test_auto_fits_the_mixture_when_skill_switches_inside_episodes_and_keeps_consensus_otherwise():
    from test_components import per_operator_fleet

    lapsing, truth = lapsing_fleet([0.2, 0.4, 0.6])
    res = fit_stage1(lapsing, Stage1Config(model="auto", restarts=2, **FAST))
    assert res.config.model == "mixture" and res.model_choice["chosen"] == "mixture"
    assert res.model_choice["evidence_within_episodes"] < -0.1
    realised = np.array([truth[i].mean() for i in lapsing.ids])
    assert np.abs(res.alpha - realised).mean() < 0.05
    # the flat start, its refit, and a fit started from the consensus fit it replaced; the likeliest kept
    assert [r.restart for r in res.restarts] == [0, 1, 2]
    np.testing.assert_allclose(res.restarts[2].alpha_init, res.replaced.alpha, atol=1e-6)
    np.testing.assert_allclose(res.restarts[1].alpha_init, res.restarts[0].alpha, atol=1e-6)
    loglik = [float(r.reason.rsplit("held-out log-likelihood ", 1)[1]) for r in res.restarts]
    assert all(r.accepted for r in res.restarts) and loglik[res.selected] >= max(loglik) - 1e-3
    assert res.restarts[res.selected].state_dict
    whole, _ = per_operator_fleet([0.1, 0.3, 0.5, 0.7, 0.9])  # whole episodes of one skill
    kept = fit_stage1(whole, Stage1Config(model="auto", restarts=3, **FAST))
    assert kept.config.model == "consensus" and "evidence_within_episodes" not in kept.model_choice


def test_the_expert_keeps_the_mixture_fit_it_verifies_and_brings_back_the_consensus_fit_it_agrees_with_more():
    """auto's mixture fit carries the consensus fit it replaced; the answers to one query judge both."""
    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6])
    careful = GroundTruthOracle(dataset, GroundTruth(truth))
    config = Stage1Config(model="auto", restarts=2, **{**FAST, "n_queries": 8})
    res = fit_stage1(dataset, config, query=careful)
    assert res.config.model == "mixture" and res.alignment.status == AlignmentStatus.VERIFIED
    assert res.replaced is not None and res.replaced.config.model == "consensus"

    # an expert whose "good" is what the consensus fit calls good: the mixture's labels are contradicted
    again = fit_stage1(dataset, config, query=agreeing_with(res.replaced))
    asked = again.alignment.queries
    assert again.config.model == "consensus" and again.replaced is None
    assert "agree more with the consensus fit" in again.model_choice["reason"]
    assert again.alignment.status == AlignmentStatus.VERIFIED and all(again.alignment.label_correct)
    # the same samples, each now shown with the consensus fit's label and score
    row = {d: k for k, d in enumerate(again.ids)}
    for q in asked:
        assert q.score == float(again.scores[row[q.demonstrator_id]][q.index])
    assert "alignment_s" in again.timing and "total_s" in again.timing


def test_a_rival_fit_is_weighed_per_operator_by_the_answers_on_the_samples_the_two_fits_label_differently():
    """A consensus fit with the mixture fit as its rival (what auto keeps where it cannot trust the
    consensus fit and an expert will answer): each operator the fits part on keeps the fit its own
    contested answers confirm, and f is trained anew on the scores kept."""
    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6])
    realised = np.array([truth[i].mean() for i in dataset.ids])
    consensus = fit_stage1(dataset, Stage1Config(model="consensus", restarts=2, **FAST))
    mixture = fit_stage1(dataset, Stage1Config(model="mixture", **FAST))
    apart = np.abs(consensus.alpha - mixture.alpha) > RIVAL_MIN_GAP
    assert apart.sum() >= 2  # the consensus classifier fails here (test above), the mixture does not

    careful = GroundTruthOracle(dataset, GroundTruth(truth))
    contested = replace(consensus, rival=Rival(("consensus", "mixture"), mixture.alpha, mixture.scores, mixture))
    queries = contested.alignment_queries(dataset, 5)
    asked = {q.demonstrator_id for q in queries if q.contested}
    assert asked == {dataset.ids[i] for i in np.flatnonzero(apart)}
    kept = contested.aligned(decide(queries, careful(queries)), dataset)
    assert kept.model_choice["per_operator"]["fits"] == ["consensus", "mixture"]
    record = kept.model_choice["per_operator"]["operators"]
    for i, demo_id in enumerate(dataset.ids):
        if apart[i]:  # the two fits' α̂ weighed by the share of its answers each got right
            entry = record[demo_id]
            n, right, rival_right = entry["asked"], entry["consensus_right"], entry["mixture_right"]
            assert n == CONTESTED_PER_OPERATOR and right + rival_right == n
            assert (entry["consensus_alpha"], entry["mixture_alpha"]) == (consensus.alpha[i], mixture.alpha[i])
            w = right / n
            assert kept.alpha[i] == pytest.approx(w * consensus.alpha[i] + (1 - w) * mixture.alpha[i])
            assert entry["alpha"] == kept.alpha[i] and kept.scores[i].mean() == pytest.approx(kept.alpha[i], abs=0.02)
            split = f"{right}/5 consensus, {rival_right}/5 mixture"
            assert entry["kept"] == ("consensus" if w == 1 else "mixture" if w == 0 else split)
        else:
            assert demo_id not in record and kept.alpha[i] == consensus.alpha[i]
    assert np.abs(kept.alpha - realised).mean() < 0.5 * np.abs(consensus.alpha - realised).mean()
    assert kept.config.model == "mixture" and kept.alignment.status == AlignmentStatus.VERIFIED
    labels = np.concatenate([truth[i] for i in dataset.ids])
    f = kept.model.score(dataset.features()[0])  # one f for every operator, from the scores kept
    assert f[labels].mean() > 0.7 and f[~labels].mean() < 0.3

    # an expert whose "optimal" is the consensus fit's: it stands, every contest recorded as kept
    stands = replace(consensus, rival=contested.rival)
    queries = stands.alignment_queries(dataset, 5)
    same = stands.aligned(decide(queries, agreeing_with(consensus)(queries)), dataset)
    assert same is stands and same.rival is None and same.config.model == "consensus"
    np.testing.assert_array_equal(same.alpha, consensus.alpha)
    assert {v["kept"] for v in same.model_choice["per_operator"]["operators"].values()} == {"consensus"}


def test_an_untrusted_paper_fit_gets_the_mixture_fit_as_rival_and_a_flip_leaves_nothing_to_weigh():
    """auto keeps the paper's fit where the consensus model refuses the fleet or gains too little; where
    that fit is not trusted and an expert will answer, the mixture fit is its rival (em._rival), weighed
    per operator like a consensus fit's. A verdict that flips the paper's fit turns its contested labels
    into the rival's: nothing is weighed and the flipped fit stands, saying why."""
    import time

    from hetero_il_ros.core.em import _rival
    from hetero_il_ros.core.trust import assess

    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6])
    paper = fit_stage1(dataset, Stage1Config(model="paper", restarts=2, **FAST))
    assert not assess(paper, dataset).trusted  # the paper's one shared failure does not explain this fleet
    _rival(dataset, Stage1Config(model="auto", **FAST), paper, None, time.monotonic())
    assert paper.rival.names == ("paper", "mixture") and paper.rival.result.config.model == "mixture"
    assert "the paper fit is not trusted: the mixture fit is its rival" in paper.model_choice["rival"]
    apart = np.abs(paper.alpha - paper.rival.alpha) > RIVAL_MIN_GAP
    assert apart.any()

    careful = GroundTruthOracle(dataset, GroundTruth(truth))
    queries = replace(paper).alignment_queries(dataset, 5)
    assert {q.demonstrator_id for q in queries if q.contested} == {dataset.ids[i] for i in np.flatnonzero(apart)}
    kept = replace(paper).aligned(decide(queries, careful(queries)), dataset)
    assert kept.alignment.status != AlignmentStatus.FLIPPED
    record = kept.model_choice["per_operator"]["operators"]
    assert kept.model_choice["per_operator"]["fits"] == ["paper", "mixture"]
    for i in np.flatnonzero(apart):
        entry = record[dataset.ids[i]]
        w = entry["paper_right"] / entry["asked"]
        assert kept.alpha[i] == pytest.approx(w * paper.alpha[i] + (1 - w) * paper.rival.alpha[i])
    realised = np.array([truth[i].mean() for i in dataset.ids])
    assert np.abs(kept.alpha - realised).mean() < np.abs(paper.alpha - realised).mean()

    # every answer contradicting the paper's labels: its verdict flips it, and the contests are void
    contrary = replace(paper)
    queries = contrary.alignment_queries(dataset, 5)
    flipped = contrary.aligned(decide(queries, [False] * len(queries)), dataset)
    assert flipped is contrary and flipped.alignment.status == AlignmentStatus.FLIPPED and flipped.rival is None
    np.testing.assert_allclose(flipped.alpha, 1 - paper.alpha)
    per_operator = flipped.model_choice["per_operator"]
    assert per_operator["operators"] == {} and "flipped the paper fit" in per_operator["reason"]


def test_the_cross_fitted_fit_is_the_rival_only_where_it_passed_its_checks_and_they_part():
    """`_cross_fit_rival` on hand-made fits: the rival is the cross-fitted α̂ and posteriors, and there
    is none when it agrees within the gap or fails its checks (held-out gain, operators sharing π*)."""
    from hetero_il_ros.core.stage1_mixture import FIT_NAMES, _cross_fit_rival

    config = Stage1Config(model="mixture")
    posteriors = [np.array([0.9, 0.1]), np.array([0.2, 0.8, 0.3])]
    kept = np.array([0.5, 0.4])

    def cross(alpha, gain=0.5, t=10.0):
        return {"alpha": np.array(alpha), "posteriors": posteriors, "gain": gain, "t": t}

    rival = _cross_fit_rival(kept, cross([0.5, 0.4 + 2 * RIVAL_MIN_GAP]), config)
    assert rival.names == FIT_NAMES and rival.result is None
    np.testing.assert_array_equal(rival.alpha, [0.5, 0.4 + 2 * RIVAL_MIN_GAP])
    assert all(a is b for a, b in zip(rival.scores, posteriors, strict=True))
    assert _cross_fit_rival(kept, cross([0.5 + RIVAL_MIN_GAP / 2, 0.4]), config) is None  # they agree
    assert _cross_fit_rival(kept, cross([0.9, 0.9], t=config.min_heldout_t / 2), config) is None
    assert _cross_fit_rival(kept, cross([0.9, 0.0]), config) is None  # one operator alone shares "π*"


def test_a_mixture_fit_an_expert_answers_for_is_cross_fitted_and_its_rival_chosen_per_operator():
    """The cross-fitted EM runs only where an expert will answer, shown in the progress as its own fit;
    on a fleet the shared head cannot take any operator's failure it agrees with the fit kept, and
    there is no rival. A rival of the fit's own model that parts on one operator (here that operator's
    labels turned over) is contested there alone: the ground truth keeps the fit, and an expert who
    calls the rival's labels right takes its α̂ and scores for that operator, with f trained anew."""
    from hetero_il_ros.core.stage1_mixture import FIT_NAMES

    dataset, truth = lapsing_fleet([0.2, 0.4, 0.6, 0.8])
    realised = np.array([truth[i].mean() for i in dataset.ids])
    config = Stage1Config(model="mixture", precision="float32", **{**FAST, "n_queries": 5})
    seen: dict[str, int] = {}

    def progress(p) -> None:
        seen[p.model] = seen.get(p.model, 0) + 1

    fit = fit_stage1(dataset, config, progress=progress, expert=True)
    assert seen[FIT_NAMES[1]] == config.epochs and fit.rival is None and "rival" not in (fit.model_choice or {})
    assert np.abs(fit.alpha - realised).mean() < 0.03
    seen.clear()
    fit_stage1(dataset, config, progress=progress, expert=False)
    assert FIT_NAMES[1] not in seen

    turned = 1  # the rival's labels of this operator are the wrong ones
    scores = [1 - s if i == turned else s for i, s in enumerate(fit.scores)]
    fit.rival = Rival(FIT_NAMES, np.array([float(s.mean()) for s in scores]), scores)
    queries = fit.alignment_queries(dataset, 5)
    assert {q.demonstrator_id for q in queries if q.contested} == {dataset.ids[turned]}
    careful = replace(fit).aligned(decide(queries, GroundTruthOracle(dataset, GroundTruth(truth))(queries)), dataset)
    record = careful.model_choice["per_operator"]["operators"]
    assert set(record) == {dataset.ids[turned]} and record[dataset.ids[turned]]["kept"] == "mixture"
    np.testing.assert_array_equal(careful.alpha, fit.alpha)
    assert careful.model is fit.model

    rival_fit = SimpleNamespace(ids=fit.ids, scores=fit.rival.scores)  # what agreeing_with reads of a fit
    took = replace(fit).aligned(decide(queries, agreeing_with(rival_fit)(queries)), dataset)
    assert took.model_choice["per_operator"]["operators"][dataset.ids[turned]]["kept"] == FIT_NAMES[1]
    for i in range(len(dataset)):
        assert took.alpha[i] == (fit.rival.alpha[i] if i == turned else fit.alpha[i])
    assert took.config.model == "mixture" and took.model is not fit.model
    assert "chosen" not in took.model_choice  # the model stands: the choice is one of its own fits per operator
    taken = f"{dataset.ids[turned]!r} α̂ {fit.rival.alpha[turned]:.3f} ({FIT_NAMES[1]})"
    assert taken in took.model_choice["per_operator"]["reason"]
