"""Stage 1's models for operators who each fail their own way (core/consensus.py, core/components.py),
and restarts in worker processes."""

import dataclasses

import numpy as np
import pytest
import torch

from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.synthetic import synthetic_fleet

FAST = dict(lr=1e-3, epochs=20, restarts=2, batch_size=500, n_queries=0)


def per_operator_fleet(alphas, samples=1500, seed=0, episode_length=50):
    """s ~ N(0, I); π*: a = A s; operator i's own bad behaviour: a = B_i s + c_i (each distinct);
    whole episodes of `episode_length` samples are π*'s or not."""
    rng = np.random.default_rng(seed)
    s_dim, a_dim, noise = 4, 2, 0.3
    gain_opt = rng.normal(size=(a_dim, s_dim))
    arrays, truth, episodes = {}, {}, {}
    for i, alpha in enumerate(alphas):
        gain_bad = gain_opt + rng.normal(size=(a_dim, s_dim))
        offset_bad = rng.normal(size=a_dim)
        n_episodes = samples // episode_length
        good = np.zeros(n_episodes, bool)
        good[: round(alpha * n_episodes)] = True
        rng.shuffle(good)
        optimal = np.repeat(good, episode_length)
        episodes[f"op_{i}"] = np.repeat(np.arange(n_episodes), episode_length)
        states = rng.normal(size=(samples, s_dim))
        mean = np.where(optimal[:, None], states @ gain_opt.T, states @ gain_bad.T + offset_bad)
        arrays[f"op_{i}"] = (states, mean + noise * rng.normal(size=(samples, a_dim)))
        truth[f"op_{i}"] = optimal
    return FleetDataset.from_arrays(arrays, episodes=episodes), truth


def test_consensus_recovers_expertise_when_every_operator_fails_in_its_own_way():
    alphas = [0.1, 0.3, 0.5, 0.7, 0.9]
    dataset, truth = per_operator_fleet(alphas)
    realised = np.array([truth[i].mean() for i in dataset.ids])
    res = fit_stage1(dataset, Stage1Config(model="consensus", **FAST))
    assert np.abs(res.alpha - realised).mean() < 0.08
    assert list(np.argsort(res.alpha)) == list(np.argsort(realised))
    # and each sample's score says which of its samples are π*'s
    pred = np.concatenate(res.scores) > 0.5
    assert (pred == np.concatenate([truth[i] for i in dataset.ids])).mean() > 0.9
    # the paper's single π_sub cannot represent this fleet: it collapses onto one operator
    paper = fit_stage1(dataset, Stage1Config(model="paper", **FAST))
    assert np.abs(paper.alpha - realised).mean() > 0.2


def test_whole_episodes_are_called_by_their_summed_evidence_where_averaged_every_alpha_falls_short(monkeypatch):
    import hetero_il_ros.core.stage1_consensus as consensus

    dataset, truth = per_operator_fleet([0.1, 0.3, 0.5, 0.7, 0.9])
    realised = np.array([truth[i].mean() for i in dataset.ids])
    summed = fit_stage1(dataset, Stage1Config(model="consensus", **FAST))
    assert summed.homogeneity > -consensus.LAPSE_EVIDENCE  # the fleet's own evidence: whole-episode skill
    assert np.abs(summed.alpha - realised).mean() < 0.01
    np.testing.assert_allclose(summed.alpha, [s.mean() for s in summed.scores], atol=1e-6)
    monkeypatch.setattr(consensus, "LAPSE_EVIDENCE", -np.inf)  # as if skill switched inside episodes: averaged
    averaged = fit_stage1(dataset, Stage1Config(model="consensus", **FAST))
    assert (averaged.alpha <= realised + 1e-3).all() and np.abs(averaged.alpha - realised).mean() > 0.03


def test_close_expertise_is_an_estimate_for_the_consensus_model_not_a_collapse():
    """The dispersion criterion guards EM's collapse onto one α̂; the consensus weights have no such
    fixed point, so α̂ closer together than ε are kept, not refused."""
    alphas = [0.1, 0.3, 0.5, 0.7, 0.9]
    dataset, truth = per_operator_fleet(alphas)
    realised = np.array([truth[i].mean() for i in dataset.ids])
    eps = {"dispersion_eps": 0.1}  # above Var(α) = 0.08 of these levels
    res = fit_stage1(dataset, Stage1Config(model="consensus", **FAST, **eps))
    assert np.var(res.alpha) < 0.1 and np.abs(res.alpha - realised).mean() < 0.08
    assert all("Var(alpha)" not in r.reason for r in res.restarts)  # only the held-out test decides


@pytest.mark.parametrize("model", ["consensus", "mixture"])
def test_a_shared_optimum_f_scores_new_samples_as_saved_and_an_inversion_is_not_flipped(model, tmp_path):
    """π* is what the operators share (consensus, mixture): there is no alternative to call optimal instead."""
    from hetero_il_ros.core.alignment import AlignmentOutcome

    dataset, _ = per_operator_fleet([0.2, 0.5, 0.8], samples=1000)
    res = fit_stage1(dataset, Stage1Config(model=model, **FAST))
    x, _ = dataset.features()
    res.model.save(tmp_path / "m", res.metadata())
    loaded, meta = ScoringModel.load(tmp_path / "m")
    assert meta["model"] == model
    np.testing.assert_array_equal(loaded.score(x), res.model.score(x))
    assert 0.0 <= loaded.score(x).min() and loaded.score(x).max() <= 1.0
    if model == "consensus":  # its f is the shares W itself: it cannot be inverted at all
        assert meta["head"] == "consensus"
        with pytest.raises(ValueError, match="no alternative"):
            loaded.flip()
    # an expert who calls the confident π* samples wrong makes the verdict inconsistent: no flip
    alpha = res.alpha.copy()
    res.apply_alignment(AlignmentOutcome("flipped"))
    assert res.alignment.status == "inconsistent"
    np.testing.assert_array_equal(res.alpha, alpha)


def test_a_flip_trades_optimal_and_shared_components_in_f_alpha_and_scores():
    dataset, _ = per_operator_fleet([0.2, 0.8], samples=600)
    res = fit_stage1(dataset, Stage1Config(model="components", **{**FAST, "restarts": 1, "epochs": 5}))
    x, _ = dataset.features()
    f_before, alpha, sigma = res.model.score(x), res.alpha.copy(), res.sigma.copy()
    scores, alt = [s.copy() for s in res.scores], [s.copy() for s in res.alt_scores]
    res.model.flip()
    f_flipped = res.model.score(x)
    res.model.flip()
    np.testing.assert_allclose(res.model.score(x), f_before, atol=1e-6)  # a flip is its own inverse
    assert not np.allclose(f_flipped, f_before)
    from hetero_il_ros.core.alignment import AlignmentOutcome

    res.apply_alignment(AlignmentOutcome("flipped"))
    np.testing.assert_array_equal(res.alpha, sigma)
    np.testing.assert_array_equal(res.sigma, alpha)
    for a, b in zip(res.scores, alt, strict=True):
        np.testing.assert_array_equal(a, b)
    assert res.scores[0] is not scores[0]


def test_component_model_saves_and_loads_with_its_components(tmp_path):
    model = ScoringModel(4, 2, (16,), outputs=5, head="components")
    model.save(tmp_path / "m", {"note": "x"})
    loaded, meta = ScoringModel.load(tmp_path / "m")
    assert meta["outputs"] == 5 and loaded.head == "components"
    x = torch.randn(7, 6)
    torch.testing.assert_close(loaded(x), model(x))
    with pytest.raises(ValueError, match="outputs"):
        ScoringModel(4, 2, outputs=2)


@pytest.mark.parametrize("model", ["paper", "components"])
def test_restarts_in_worker_processes_equal_the_sequential_run(model):
    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=800, seed=0)
    cfg = dict(model=model, lr=1e-3, epochs=10, restarts=3, n_queries=0)
    events = {1: [], 2: []}
    runs = {w: fit_stage1(dataset, Stage1Config(**cfg, workers=w), progress=events[w].append) for w in (1, 2)}
    np.testing.assert_array_equal(runs[1].alpha, runs[2].alpha)
    for a, b in zip(runs[1].restarts, runs[2].restarts, strict=True):
        assert a.state_dict.keys() == b.state_dict.keys()
        assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    # every epoch of every restart was reported, from the workers as from the sequential run
    assert len(events[1]) == len(events[2]) == 3 * 10
    assert sorted((e.restart, e.epoch) for e in events[2]) == sorted((e.restart, e.epoch) for e in events[1])


def test_auto_keeps_the_papers_model_for_one_shared_failure_and_consensus_for_many():
    shared, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=1, episode_length=50)
    res = fit_stage1(shared, Stage1Config(model="auto", **FAST))
    assert res.model_choice["chosen"] == "paper" and res.config.model == "paper"
    gains = res.model_choice["heldout_gain"]
    assert gains["paper"] >= 0.9 * gains["consensus"]
    per_operator, truth = per_operator_fleet([0.1, 0.3, 0.5, 0.7, 0.9])
    res = fit_stage1(per_operator, Stage1Config(model="auto", **FAST))
    assert res.model_choice["chosen"] == "consensus", res.model_choice
    assert "their own ways" in res.model_choice["reason"]
    realised = np.array([truth[i].mean() for i in per_operator.ids])
    assert np.abs(res.alpha - realised).mean() < 0.08
    assert res.metadata()["model_choice"]["chosen"] == "consensus"


def test_auto_does_not_keep_the_papers_model_when_its_restarts_disagree():
    from hetero_il_ros.core.em import _choose

    shared, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=1, episode_length=50)
    paper = fit_stage1(shared, Stage1Config(model="paper", **FAST))
    consensus = fit_stage1(shared, Stage1Config(model="consensus", **FAST))
    assert _choose({"paper": paper, "consensus": consensus}).config.model == "paper"
    # another accepted restart that parts from the selected one on an operator by 0.5
    other = next(r for r in paper.restarts if r.restart != paper.selected)
    other.accepted = True
    other.alpha = paper.alpha + np.array([0.5, 0.0, 0.0])
    other.sigma = 1.0 - other.alpha
    chosen = _choose({"paper": paper, "consensus": consensus})
    assert chosen.config.model == "consensus"
    assert "the paper's restarts disagree by up to 0.50" in chosen.model_choice["reason"]


def test_auto_does_not_keep_the_papers_model_when_it_puts_every_operator_at_0_or_1_and_the_classifier_does_not():
    """As the paper's model did on a lapsing Swimmer fleet (α̂ 0, 0, 1, 1, 1, 1 against 0.10-0.89) while
    its held-out gain passed: it found who recorded what. Where the consensus fit is all-or-nothing too,
    the fleet may be so, and the gains decide as before."""
    from hetero_il_ros.core.em import _choose

    shared, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=1500, seed=1, episode_length=50)
    paper = fit_stage1(shared, Stage1Config(model="paper", **FAST))
    consensus = fit_stage1(shared, Stage1Config(model="consensus", **FAST))
    assert _choose({"paper": paper, "consensus": consensus}).config.model == "paper"
    split = dataclasses.replace(paper, alpha=np.array([0.0, 1.0, 1.0]))
    chosen = _choose({"paper": split, "consensus": consensus})
    assert chosen.config.model == "consensus"
    reason = chosen.model_choice["reason"]
    assert "the paper's model puts every operator at 0 or 1 where the classifier does not" in reason
    both = dataclasses.replace(consensus, alpha=np.array([0.003, 0.0, 1.0]))
    assert _choose({"paper": split, "consensus": both}).config.model == "paper"


def _running(pid: int) -> bool:
    """Whether the OS still runs `pid` (a zombie has ended: it only waits to be reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def test_a_stop_request_during_parallel_restarts_ends_the_fit_at_once():
    import multiprocessing
    import time

    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.8], samples=3000, seed=0)
    before = {p.pid for p in multiprocessing.active_children()}
    workers: set[int] = set()

    class Stop(Exception):
        pass

    def stop_after_first(event) -> None:
        workers.update(p.pid for p in multiprocessing.active_children() if p.pid not in before)
        raise Stop

    t0 = time.monotonic()
    with pytest.raises(Stop):
        fit_stage1(dataset, Stage1Config(epochs=200, restarts=4, workers=2), progress=stop_after_first)
    assert time.monotonic() - t0 < 10  # 4 restarts x 200 epochs would take minutes
    assert len(workers) == 2
    # no worker left running, asked of the OS (a worker left behind would still be training its 200
    # epochs long after this); a killed one may take a moment to end on a loaded machine
    deadline = time.monotonic() + 10
    while any(_running(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert [pid for pid in workers if _running(pid)] == []


def test_a_flip_of_the_papers_model_turns_alpha_into_one_minus_alpha():
    from hetero_il_ros.core.alignment import AlignmentOutcome

    dataset, _, _ = synthetic_fleet([0.2, 0.8], samples=600, seed=0)
    res = fit_stage1(dataset, Stage1Config(model="paper", **{**FAST, "restarts": 1, "epochs": 5}))
    alpha, scores = res.alpha.copy(), [s.copy() for s in res.scores]
    res.apply_alignment(AlignmentOutcome("flipped"))
    np.testing.assert_allclose(res.alpha, 1.0 - alpha)
    for new, old in zip(res.scores, scores, strict=True):
        np.testing.assert_allclose(new, 1.0 - old, atol=1e-6)
