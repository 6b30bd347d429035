"""The scoring and training sessions without ROS: what the scorer and trainer nodes drive, driven here."""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from hetero_il_ros.app.contracts import ScorerPhase, TrainerPhase
from hetero_il_ros.app.scoring import ANSWERED_BY, ScoringSession
from hetero_il_ros.app.settings import ScorerSettings
from hetero_il_ros.app.training import POLICY, Expertise, Report, TrainerSettings, TrainingSession
from hetero_il_ros.core.alignment import AlignmentStatus, GroundTruthOracle
from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.samples import Samples
from hetero_il_ros.core.stage1_base import Stage1Result
from hetero_il_ros.core.stage1_config import Stage1Config
from hetero_il_ros.core.synthetic import synthetic_fleet
from hetero_il_ros.fleet_transport import FleetAssembler, make_chunks
from hetero_il_ros.run_output import EXPERTISE_JSON, TRUST_JSON

LOG = logging.getLogger("test_sessions")


@dataclass
class Fleet:
    """A fleet as the scorer node holds it: the real assembler, filled with the real chunks."""

    assembler: FleetAssembler
    last_chunk: float = 0.0
    finished: bool | None = None
    error: str = ""


def assembled(dataset) -> Fleet:
    asm = FleetAssembler()
    for d in dataset:
        record = Samples.of(d.states, d.actions, d.episodes, np.arange(len(d)))
        for c in make_chunks("test", d.demonstrator_id, "", record, 300):
            asm.add(c)
    return Fleet(asm)


def run_until(condition, timeout: float = 120.0, tick=None) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        if tick:
            tick()
        time.sleep(0.05)


def run_session(tmp_path, dataset, config, until: ScorerPhase, **settings):
    """A session on `dataset` ticked until phase `until`: the session, what it published, its fleet."""
    published = []
    given = ScorerSettings(output_dir=str(tmp_path / "out"), expected_demonstrators=len(dataset), **settings)
    session = ScoringSession(given, config, LOG, published.append)
    source = assembled(dataset)
    run_until(lambda: session.phase == until, tick=lambda: session.tick(source))
    return session, published, source


def before_each_save(monkeypatch, hook) -> list:
    """Run `hook(saved)` before each save of the session's run (it may sleep or raise); returns the
    list of the saves that went through (their model folders)."""
    import hetero_il_ros.app.scoring as scoring

    saved, save_run = [], scoring.save_run

    def hooked(*args, **kwargs):
        hook(saved)
        saved.append(save_run(*args, **kwargs))
        return saved[-1]

    monkeypatch.setattr(scoring, "save_run", hooked)
    return saved


@pytest.fixture
def fleet():
    return synthetic_fleet([0.15, 0.5, 0.85], samples=800, separation=6.0, seed=0, episode_length=50)


def test_scoring_collects_fits_awaits_the_verdict_publishes_and_saves_the_exchange(tmp_path, fleet, fast_config):
    dataset, truth, _ = fleet
    published = []
    settings = ScorerSettings(output_dir=str(tmp_path / "out"), expected_demonstrators=3)
    session = ScoringSession(settings, fast_config, LOG, published.append)
    source = assembled(dataset)
    assert session.query(0).message.startswith("no model yet (phase waiting)")
    session.tick(source)
    assert session.phase == ScorerPhase.TRAINING
    run_until(lambda: session.phase == ScorerPhase.AWAITING_VERDICT)
    assert not published  # held for the verdict
    asked = session.query(0)
    assert asked.ok and len(asked.queries) == fast_config.n_queries + 2 * fast_config.label_checks
    assert not session.verdict("nope", [], False).ok
    answers = GroundTruthOracle(session.dataset, truth)(asked.queries)
    assert not session.verdict(asked.query_id, answers[:-1], False).ok  # one answer short: refused, nothing changed
    assert session.phase == ScorerPhase.AWAITING_VERDICT and not published
    took = session.verdict(asked.query_id, answers, False)
    assert took.ok and session.phase == ScorerPhase.DONE and len(published) == 1
    assert published[0].run_id.endswith("-r1") and published[0].result.alignment.status in ("verified", "flipped")
    again = session.verdict(asked.query_id, answers, True)
    assert not again.ok and "is already answered" in again.message
    meta = json.loads((tmp_path / "out" / "model" / "model.json").read_text())
    stored = [
        tuple(q[k] for k in ("demonstrator_id", "index", "predicted_optimal", "represents"))
        for q in meta["alignment_queries"]
    ]
    assert stored == [(q.demonstrator_id, q.index, q.predicted_optimal, q.represents) for q in asked.queries]
    assert meta["alignment_answers"] == list(answers) and meta["alignment_answered_by"] == ANSWERED_BY
    part = session.scores("demo_1", 10, 20)
    np.testing.assert_array_equal(part.scores, published[0].result.scores[1][10:20])
    session.close()


def test_while_a_verdict_is_applied_the_services_answer_from_the_result_published_before(
    tmp_path, fleet, fast_config, monkeypatch
):
    """Applying a verdict (which can train f anew) holds nothing the other services need: scores and
    queries answer meanwhile, a second verdict and the verdict timeout are held off, and the verdict
    then publishes as it would have. The real `aligned` runs, gated so the test sees the middle."""
    dataset, truth, _ = fleet
    session, published, source = run_session(
        tmp_path, dataset, fast_config, ScorerPhase.AWAITING_VERDICT, verdict_timeout_s=1.0
    )
    before = [s.copy() for s in session.result.scores]
    asked, other = session.query(0), session.query(0)
    answers = GroundTruthOracle(session.dataset, truth)(asked.queries)
    gate, entered = threading.Event(), threading.Event()
    aligned = Stage1Result.aligned

    def gated(result, outcome, data):
        entered.set()
        assert gate.wait(60)
        return aligned(result, outcome, data)

    monkeypatch.setattr(Stage1Result, "aligned", gated)
    took = []
    applying = threading.Thread(target=lambda: took.append(session.verdict(asked.query_id, answers, False)))
    applying.start()
    assert entered.wait(30)
    t0 = time.monotonic()
    part = session.scores("demo_1", 0, 20)
    assert part.ok and np.array_equal(part.scores, before[1][:20])
    assert session.query(0).ok
    second = session.verdict(other.query_id, answers, False)
    assert not second.ok and "another verdict is being applied" in second.message
    assert time.monotonic() - t0 < 5.0  # answered at once, not after the verdict
    assert session.training() and session.message == "applying the expert's verdict"
    time.sleep(1.0)  # the verdict timeout passes while the verdict is applied: it must not publish
    session.tick(source)
    assert not published and session.phase == ScorerPhase.AWAITING_VERDICT
    gate.set()
    applying.join(60)
    assert took[0].ok and took[0].message.startswith("expert verdict: ")
    assert len(published) == 1 and published[0].run_id.endswith("-r1")
    assert published[0].result.alignment.status in ("verified", "flipped")
    assert session.phase == ScorerPhase.DONE and not session.training()
    late = session.verdict(other.query_id, answers, True)  # asked before r1: stale
    assert not late.ok and "was asked before the result now published" in late.message
    session.close()


def test_a_verdict_that_fails_to_apply_changes_nothing_and_a_new_query_can_be_answered(
    tmp_path, fleet, fast_config, monkeypatch
):
    """A fault while the answers are applied (here: raised from inside `aligned`) is the caller's
    refusal with its reason: nothing published, the saved run byte-identical, the session still
    awaiting a verdict, that query closed with why, and a new query answered as usual."""
    dataset, truth, _ = fleet
    session, published, _ = run_session(tmp_path, dataset, fast_config, ScorerPhase.AWAITING_VERDICT)
    saved = {p: p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file()}
    asked = session.query(0)
    answers = GroundTruthOracle(session.dataset, truth)(asked.queries)
    aligned = Stage1Result.aligned

    def failing(result, outcome, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Stage1Result, "aligned", failing)
    failed = session.verdict(asked.query_id, answers, False)
    assert not failed.ok and "applying the verdict failed (OSError" in failed.message
    assert "No space left on device" in failed.message and "nothing changed" in failed.message
    assert not published and session.phase == ScorerPhase.AWAITING_VERDICT and not session.training()
    assert {p: p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file()} == saved
    again = session.verdict(asked.query_id, answers, False)
    assert not again.ok and "applying that verdict failed" in again.message
    monkeypatch.setattr(Stage1Result, "aligned", aligned)
    fresh = session.query(0)
    took = session.verdict(fresh.query_id, GroundTruthOracle(session.dataset, truth)(fresh.queries), False)
    assert took.ok and len(published) == 1 and session.phase == ScorerPhase.DONE
    session.close()


def test_the_phase_says_awaiting_verdict_only_once_the_run_is_on_disk(tmp_path, fleet, fast_config, monkeypatch):
    """A watcher that sees `awaiting_verdict` (on the status topic, or here) and reads the output folder
    finds the whole run there, however slow the disk: the save comes before the phase, not after."""
    before_each_save(monkeypatch, lambda saved: time.sleep(1.0))
    dataset, _, _ = fleet
    session, _, _ = run_session(tmp_path, dataset, fast_config, ScorerPhase.AWAITING_VERDICT)
    saved = {p.name for p in (tmp_path / "out").rglob("*") if p.is_file()}
    assert {EXPERTISE_JSON, TRUST_JSON, "scores.npz"} <= saved, saved
    session.close()


@pytest.mark.parametrize("when", ["the fit's end", "the verdict timeout", "the verdict"])
def test_a_result_that_cannot_be_saved_fails_the_session_naming_the_folder(
    tmp_path, fleet, fast_config, monkeypatch, when
):
    """A full disk when the result is saved is the session's failure with where and why, not a
    thread that dies with the phase left at `training`, a timer that raises or a verdict call that
    does; nothing is published."""
    saves_before_full = 0 if when == "the fit's end" else 1

    def filling(saved: list) -> None:
        if len(saved) == saves_before_full:
            raise OSError(28, "No space left on device")

    saves = before_each_save(monkeypatch, filling)
    dataset, truth, _ = fleet
    timeout = 0.0 if when == "the verdict timeout" else 300.0
    until = ScorerPhase.AWAITING_VERDICT if when == "the verdict" else ScorerPhase.FAILED
    session, published, _ = run_session(tmp_path, dataset, fast_config, until, verdict_timeout_s=timeout)
    if when == "the verdict":
        asked = session.query(0)
        answer = session.verdict(asked.query_id, GroundTruthOracle(session.dataset, truth)(asked.queries), False)
        assert not answer.ok and answer.message.startswith("the verdict was applied but could not be saved: ")
        assert session.phase == ScorerPhase.FAILED
    assert len(saves) == saves_before_full
    assert session.message.startswith(f"saving the result into {tmp_path / 'out'} failed (")
    assert "No space left on device" in session.message and "run again" in session.message
    assert not published and not session.training()
    session.close()


def test_without_a_verdict_in_time_the_result_is_published_as_timeout(tmp_path, fleet, fast_config):
    dataset, _, _ = fleet
    session, published, _ = run_session(tmp_path, dataset, fast_config, ScorerPhase.DONE, verdict_timeout_s=0.0)
    assert published[0].result.alignment.status == AlignmentStatus.TIMEOUT
    assert session.message == "no verdict before the timeout: orientation unverified"
    session.close()


def test_a_demonstrator_streamed_twice_under_two_names_is_skipped_and_the_rest_scored(tmp_path, fleet, fast_config):
    dataset, _, _ = fleet
    source = assembled(dataset)
    first = list(dataset)[1]
    record = Samples.of(first.states, first.actions, first.episodes, np.arange(len(first)))
    for c in make_chunks("test", "demo_1_again", "", record, 300):
        source.assembler.add(c)
    published = []
    settings = ScorerSettings(output_dir=str(tmp_path / "out"), expected_demonstrators=4, wait_for_verdict=False)
    session = ScoringSession(settings, fast_config, LOG, published.append)
    run_until(lambda: session.phase == ScorerPhase.DONE, tick=lambda: session.tick(source))
    assert session.skipped == {
        "demo_1_again": f"its {len(first)} samples are exactly those of 'demo_1' (one recording under two "
        "names?): scored once, as 'demo_1'"
    }
    assert list(published[0].result.ids) == list(dataset.ids)
    session.close()


def test_a_fleet_that_cannot_be_read_fails_the_session_with_its_reason(tmp_path, fast_config):
    session = ScoringSession(ScorerSettings(output_dir=str(tmp_path / "out")), fast_config, LOG, print)
    session.tick(Fleet(FleetAssembler(), finished=True, error="cannot read the fleet 'x'"))
    assert (session.phase, session.message) == (ScorerPhase.FAILED, "cannot read the fleet 'x'")
    session.close()


def test_a_session_refuses_an_output_dir_it_cannot_have_before_making_anything(tmp_path, fast_config):
    from test_curation import write_fleet

    from hetero_il_ros.app.output_folder import OutputFolderError
    from hetero_il_ros.core.folder_lock import FolderLock

    bags = tmp_path / "bags"
    write_fleet(bags, samples=50)
    before = {p: p.read_bytes() for p in bags.rglob("*") if p.is_file()}
    inside = ScorerSettings(output_dir=str(bags / "demo_0" / "out"), fleet=str(bags))
    with pytest.raises(OutputFolderError, match=r"output_dir .*demo_0/out lies inside the fleet's bag .*demo_0"):
        ScoringSession(inside, fast_config, LOG, print)
    assert {p: p.read_bytes() for p in bags.rglob("*") if p.is_file()} == before
    assert not (bags / "demo_0" / "out").exists()
    with FolderLock(tmp_path / "held", "another scorer"):
        with pytest.raises(OutputFolderError, match=r"held is in use by another writer \(pid \d+: another scorer"):
            ScoringSession(ScorerSettings(output_dir=str(tmp_path / "held")), fast_config, LOG, print)
    beside = ScoringSession(ScorerSettings(output_dir=str(tmp_path / "out"), fleet=str(bags)), fast_config, LOG, print)
    assert (tmp_path / "out" / ".lock").is_file()  # outside the fleet: taken
    beside.close()


@pytest.fixture(scope="module")
def hopper_model(tmp_path_factory):
    """A Stage 1 model of two demonstrators of Hopper's dimensions, saved as the scorer saves one."""
    from hetero_il_ros.core.em import Stage1Config, train_scoring_model

    rng = np.random.default_rng(0)
    arrays = {f"demo_{i}": (rng.normal(size=(200, 11)), rng.normal(size=(200, 3)).clip(-1, 1)) for i in range(2)}
    numbers = np.arange(200)  # episodes of 50 steps, as the fleet transport delivers every fleet
    dataset = FleetDataset.from_arrays(
        arrays, episodes=dict.fromkeys(arrays, numbers // 50), steps=dict.fromkeys(arrays, numbers % 50)
    )
    model = train_scoring_model(dataset, np.array([0.3, 0.7]), Stage1Config(hidden=(16, 16), epochs=2))
    model_dir = tmp_path_factory.mktemp("scorer") / "model"
    meta = {"demonstrators": dataset.ids, "alpha": [0.3, 0.7], "alpha_prime": 0.5, "run_id": "r", "revision": 1}
    model.save(model_dir, meta)
    return dataset, Expertise("r-r1", "verified", str(model_dir), tuple(dataset.ids), (200, 200), True, ())


TINY = TrainerSettings(env_steps=100, learning_starts=50, f_steps=5, eval_episodes=1, iterations=1)


def test_training_starts_reports_each_iteration_and_resumes_from_its_checkpoint(tmp_path, hopper_model):
    dataset, expertise = hopper_model
    reports = []
    session = TrainingSession(dataclasses.replace(TINY, checkpoint_dir=str(tmp_path)), LOG, reports.append)
    assert session.wanted() is None
    session.offer(dataclasses.replace(expertise, run_id="r-r0"))  # model_dir holds r-r1: stale, not taken
    assert session.wanted() is None
    session.offer(expertise)
    assert session.wanted() == list(expertise.ids)
    session.start(dataset)
    run_until(lambda: not session.running())
    assert [(r.phase, r.iteration) for r in reports] == [(TrainerPhase.DONE, 1)] and (tmp_path / POLICY).is_file()
    started = json.loads((tmp_path / "started_from.json").read_text())
    (tmp_path / "started_from.json").unlink()  # the checkpoint alone must carry what the run learns from
    resumed = TrainingSession(
        dataclasses.replace(TINY, checkpoint_dir=str(tmp_path), iterations=2), LOG, reports.append
    )
    resumed.offer(dataclasses.replace(expertise, trusted=False, trust_reasons=("not this run's verdict",)))
    resumed.start(dataset)
    run_until(lambda: not resumed.running())
    assert [(r.phase, r.iteration) for r in reports[1:]] == [(TrainerPhase.DONE, 2)]  # on from 1, not from 0
    for written in (tmp_path / POLICY, tmp_path / "policies" / "iter_0002.safetensors"):
        assert json.loads(written.with_suffix(".json").read_text())["stage1"] == started


def train_once(tmp_path, expertise: Expertise, dataset: FleetDataset, caplog) -> tuple[list[Report], list[str]]:
    """One tiny training run to its end: its reports and the warnings it logged."""
    reports = []
    session = TrainingSession(dataclasses.replace(TINY, checkpoint_dir=str(tmp_path)), LOG, reports.append)
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        session.offer(expertise)
        session.start(dataset)
        run_until(lambda: not session.running())
    return reports, [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def test_a_policy_trained_from_an_untrusted_fit_says_so_in_every_output(tmp_path, hopper_model, caplog):
    dataset, expertise = hopper_model
    reason = "the interval of 'demo_0' is 0.10-0.60: too wide to act on"
    untrusted = dataclasses.replace(expertise, trusted=False, trust_reasons=(reason,))
    reports, warned = train_once(tmp_path, untrusted, dataset, caplog)
    assert len(warned) == 2 and all(f"r-r1 it learns from is UNTRUSTED ({reason})" in w for w in warned)
    assert warned[1].startswith("Stage 2 starts, but")
    assert reports[-1].phase == TrainerPhase.DONE and f"is UNTRUSTED ({reason})" in reports[-1].message
    started = json.loads((tmp_path / "started_from.json").read_text())
    policy = json.loads((tmp_path / POLICY).with_suffix(".json").read_text())
    snapshot = json.loads((tmp_path / "policies" / "iter_0001.json").read_text())  # each iteration's actor
    assert (
        started
        == policy["stage1"]
        == snapshot["stage1"]
        == {
            "run_id": "r-r1",
            "alignment": "verified",
            "model_dir": expertise.model_dir,
            "trusted": False,
            "trust_reasons": [reason],
        }
    )


def test_a_policy_trained_from_a_trusted_fit_carries_no_warning(tmp_path, hopper_model, caplog):
    dataset, expertise = hopper_model
    reports, warned = train_once(tmp_path, expertise, dataset, caplog)
    assert not warned and reports[-1].phase == TrainerPhase.DONE and "UNTRUSTED" not in reports[-1].message
    assert json.loads((tmp_path / POLICY).with_suffix(".json").read_text())["stage1"]["trusted"] is True


def test_a_fleet_of_other_sizes_than_the_model_s_fails_the_training(tmp_path, hopper_model):
    dataset, expertise = hopper_model
    reports = []
    session = TrainingSession(dataclasses.replace(TINY, checkpoint_dir=str(tmp_path)), LOG, reports.append)
    session.offer(dataclasses.replace(expertise, num_samples=(200, 199)))
    session.start(dataset)
    assert session.phase == TrainerPhase.FAILED and reports[-1].phase == TrainerPhase.FAILED
    assert "the fleet received has [200, 200] samples, the expertise scored [200, 199]" in reports[-1].message


def test_a_verdict_that_contradicts_the_mixture_fit_publishes_the_consensus_fit_it_replaced(tmp_path):
    """auto on a lapsing fleet fits the mixture; answers that agree with the consensus fit it
    replaced, not with it, bring that fit back: published, saved, and said in the verdict's message."""
    from test_mixture import agreeing_with, lapsing_fleet

    from hetero_il_ros.core.em import Stage1Config

    dataset, _ = lapsing_fleet([0.2, 0.4, 0.6])
    config = Stage1Config(model="auto", restarts=2, lr=1e-3, epochs=30, batch_size=500, n_queries=6, workers=1)
    published = []
    settings = ScorerSettings(output_dir=str(tmp_path / "out"), expected_demonstrators=3)
    session = ScoringSession(settings, config, LOG, published.append)
    session.tick(assembled(dataset))
    run_until(lambda: session.phase == ScorerPhase.AWAITING_VERDICT, timeout=300)
    assert session.result.config.model == "mixture"
    asked = session.query(0)
    answers = agreeing_with(session.result.replaced)(asked.queries)
    took = session.verdict(asked.query_id, answers, False)
    assert took.ok and "the consensus fit is kept: the expert's answers contradict the mixture fit" in took.message
    assert published[-1].result.config.model == "consensus"
    saved = json.loads((tmp_path / "out" / "model" / "model.json").read_text())
    assert saved["model"] == "consensus" and saved["alignment"] == AlignmentStatus.VERIFIED
    assert saved["model_choice"]["chosen"] == "consensus"


def test_an_untrusted_consensus_fit_gets_a_rival_and_the_verdict_weighs_it_per_operator(tmp_path):
    """The scorer awaiting a verdict fits the mixture model beside an untrusted consensus fit; the query
    contests the operators they part on, and the verdict publishes and saves each operator's α̂
    weighed between the fits."""
    from test_components import per_operator_fleet

    dataset, truth = per_operator_fleet([0.1, 0.3, 0.5, 0.7, 0.9], samples=600, episode_length=100)
    config = Stage1Config(lr=1e-3, epochs=30, batch_size=500, restarts=3, n_queries=5, workers=1)
    published = []
    settings = ScorerSettings(output_dir=str(tmp_path / "out"), expected_demonstrators=5)
    session = ScoringSession(settings, config, LOG, published.append)
    source = assembled(dataset)
    run_until(lambda: session.phase == ScorerPhase.AWAITING_VERDICT, tick=lambda: session.tick(source))
    fitted = session.result
    assert fitted.config.model == "consensus" and fitted.rival is not None and "rival" in fitted.model_choice
    rival_alpha = fitted.rival.alpha.copy()
    asked = session.query(0)
    contested = [q for q in asked.queries if q.contested]
    plain = len(asked.queries) - len(contested)
    assert plain == config.n_queries + 2 * config.label_checks and contested
    answers = GroundTruthOracle(session.dataset, GroundTruth(truth))(asked.queries)
    took = session.verdict(asked.query_id, answers, False)
    assert took.ok and session.phase == ScorerPhase.DONE and len(published) == 1
    kept = published[0].result
    record = kept.model_choice["per_operator"]["operators"]
    assert set(record) == {q.demonstrator_id for q in contested}
    for i, demo_id in enumerate(kept.ids):  # each contested α̂ weighed between the fits by its answers
        if demo_id not in record:
            assert kept.alpha[i] == fitted.alpha[i]
            continue
        entry = record[demo_id]
        w = entry["consensus_right"] / entry["asked"]
        assert (entry["consensus_alpha"], entry["mixture_alpha"]) == (fitted.alpha[i], rival_alpha[i])
        assert kept.alpha[i] == pytest.approx(w * fitted.alpha[i] + (1 - w) * rival_alpha[i])
    assert kept.model_choice["per_operator"]["reason"] in session.message
    realised = np.array([truth[i].mean() for i in dataset.ids])
    assert np.abs(kept.alpha - realised).mean() <= np.abs(fitted.alpha - realised).mean()
    meta = json.loads((tmp_path / "out" / "model" / "model.json").read_text())
    assert meta["model_choice"]["per_operator"]["operators"] == record
    assert [q["contested"] for q in meta["alignment_queries"]] == [q.contested for q in asked.queries]
    session.close()
