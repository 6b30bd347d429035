"""Curation outputs: scored bags, the curated export, the fleet report and their command line."""

import base64
import html
import json
import shutil
import zlib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import CRCValidationError, StreamReader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

from hetero_il_ros.bag_io.reader import read_demo_bag
from hetero_il_ros.bag_io.scored import write_scored_bag
from hetero_il_ros.bag_io.topics import SAMPLE_TOPIC, SCORE_TOPIC
from hetero_il_ros.bag_io.writer import BagExistsError, DemoBagWriter
from hetero_il_ros.cli import main
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.synthetic import synthetic_fleet
from hetero_il_ros.core.trust import assess
from hetero_il_ros.curation import select, top_k_count

EPISODE = 50  # steps per episode in the test fleets
PNG = b"\x89PNG\r\n\x1a\n"


def write_fleet(root: Path, alphas=(0.2, 0.55, 0.9), samples=300, nan_rows=(7,)) -> Path:
    """A fleet folder of bags from a synthetic fleet; `nan_rows` of each demonstrator hold NaN states."""
    dataset, truth, _ = synthetic_fleet(alphas, samples=samples, separation=6.0, seed=3, episode_length=EPISODE)
    for d in dataset:
        states = d.states.copy()
        states[list(nan_rows)] = np.nan
        with DemoBagWriter(root / d.demonstrator_id, d.demonstrator_id) as w:
            for i in range(len(d)):
                optimal = bool(truth.labels[d.demonstrator_id][i])
                w.write(i // EPISODE, i % EPISODE, 1_000_000_000 + i * 8_000_000, states[i], d.actions[i], optimal)
    return root


def bag_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def mcap_file(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


@pytest.fixture(scope="module")
def scored_run(tmp_path_factory):
    """A recorded fleet and what `hetero-il score --out` writes for it (tiny settings: seconds)."""
    root = tmp_path_factory.mktemp("scored")
    fleet = write_fleet(root / "fleet")
    args = ["score", "--fleet", str(fleet), "--restarts", "1", "--epochs", "10", "--lr", "1e-3"]
    untrusted = ["--accept-untrusted"]  # tiny settings: wide intervals
    assert main([*args, "--batch-size", "300", "--out", str(root / "run"), *untrusted]) == 0
    return fleet, root / "run"


# --- scored bags -------------------------------------------------------------------------------


@pytest.fixture
def scored_bag(tmp_path):
    write_fleet(tmp_path / "fleet", alphas=(0.5, 0.5), samples=230, nan_rows=(3, 120))
    source = tmp_path / "fleet" / "demo_0"
    rec = read_demo_bag(source)
    demo = next(iter(FleetDataset.from_arrays({"demo_0": (rec.states, rec.actions)}, min_demonstrators=1)))
    keys = np.stack([rec.episodes[demo.source_index], rec.steps[demo.source_index]], axis=1)
    scores = np.random.default_rng(0).random(len(demo)).astype(np.float32)
    before = {p.name: p.read_bytes() for p in source.iterdir()}
    summary = write_scored_bag(source, tmp_path / "scored", "demo_0", scores, keys)
    return source, tmp_path / "scored", scores, keys, before, summary


def test_scored_bag_keeps_every_message_and_adds_one_score_per_scored_sample(scored_bag):
    source, out, scores, keys, before, summary = scored_bag
    assert {p.name: p.read_bytes() for p in source.iterdir()} == before  # the input is untouched
    original = bag_messages(source)
    copied = bag_messages(out)
    assert [m for m in copied if m[0] != SCORE_TOPIC] == original  # every message, byte for byte, in order
    assert summary.messages_copied == len(original) and summary.scores_written == len(scores) == 228
    assert summary.unscored == 2  # the two NaN samples the dataset dropped

    # no type registration: the definitions travel in the bag
    with AnyReader([out]) as reader:
        by_topic = {c.topic: c for c in reader.connections}
        with AnyReader([source]) as src:
            for c in src.connections:
                assert (by_topic[c.topic].msgtype, by_topic[c.topic].digest) == (c.msgtype, c.digest)
                assert by_topic[c.topic].msgdef.data == c.msgdef.data
        samples = {}
        for c, t, raw in reader.messages(connections=[by_topic[SAMPLE_TOPIC]]):
            samples[len(samples)] = (t, reader.deserialize(raw, c.msgtype))
        got = {}
        for c, t, raw in reader.messages(connections=[by_topic[SCORE_TOPIC]]):
            msg = reader.deserialize(raw, c.msgtype)
            sample_time, sample = samples[msg.index]  # index = position among the bag's DemoSamples
            assert t == sample_time and msg.header.stamp == sample.header.stamp
            assert (msg.episode, msg.step, msg.demonstrator_id) == (sample.episode, sample.step, "demo_0")
            got[(msg.episode, msg.step)] = msg.score
    expected = {(int(e), int(s)): float(v) for (e, s), v in zip(keys, scores, strict=True)}
    assert got == expected
    assert (0, 3) not in got and (2, 20) not in got  # never seen by the scorer: no made-up score

    with Reader(out) as reader:  # a valid rosbag2 folder: metadata.yaml agrees with the file
        assert reader.message_count == len(copied)
        assert {c.topic: c.msgcount for c in reader.connections}[SCORE_TOPIC] == len(scores)


def test_scored_bag_has_chunk_crcs_that_catch_a_flipped_byte(scored_bag, tmp_path):
    _, out, _, _, _, summary = scored_bag
    path = mcap_file(out)
    with open(path, "rb") as f:
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) == summary.messages_copied + 228
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.compression == "zstd" for c in chunks)
    for c in chunks:
        assert c.uncompressed_crc != 0 and zlib.crc32(zstandard.decompress(c.data)) == c.uncompressed_crc

    with open(path, "rb") as f:
        index = make_reader(f).get_summary().chunk_indexes[0]
    data = path.read_bytes()
    chunk_end = index.chunk_start_offset + index.chunk_length
    damaged = tmp_path / "damaged.mcap"
    for back in range(index.compressed_size // 3, index.compressed_size, 97):  # find a flip zstd lets through
        garbled = bytearray(data)
        garbled[chunk_end - back] ^= 0xFF
        damaged.write_bytes(garbled)
        try:
            with open(damaged, "rb") as f:
                sum(1 for _ in make_reader(f).iter_messages())
        except Exception:
            continue
        break
    else:
        pytest.fail("every flipped byte broke zstd itself: no silent corruption to catch")
    with open(damaged, "rb") as f, pytest.raises(CRCValidationError):
        sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages())
    with AnyReader([damaged]) as reader, pytest.raises(Exception, match="[Cc]hecksum"):
        sum(1 for _ in reader.messages())


def test_scored_bag_refuses_existing_output_and_scores_of_another_bag(scored_bag, tmp_path):
    source, out, scores, keys, _, _ = scored_bag
    with pytest.raises(BagExistsError, match="refusing"):
        write_scored_bag(source, out, "demo_0", scores, keys)
    wrong = keys + np.array([100, 0])  # episodes this bag does not have
    with pytest.raises(ValueError, match="match no DemoSample"):
        write_scored_bag(source, tmp_path / "other", "demo_0", scores, wrong)
    assert not (tmp_path / "other").exists() and not list(tmp_path.glob(".*partial"))
    with pytest.raises(ValueError, match="one \\(episode, step\\) per score"):
        write_scored_bag(source, tmp_path / "other", "demo_0", scores, keys[:-1])


# --- selection ---------------------------------------------------------------------------------


def test_top_k_keeps_floor_k_n_highest_with_ties_in_fleet_order():
    scores = [np.array([0.9, 0.5, 0.5, 0.1], np.float32), np.array([0.5, 0.95, 0.2], np.float32)]
    sel = select(scores, "top_k", 0.5)  # floor(0.5 * 7) = 3: 0.95, 0.9, then the first 0.5 in fleet order
    assert sel.kept == top_k_count(0.5, 7) == 3
    assert [k.tolist() for k in sel.keep] == [[True, True, False, False], [False, True, False]]
    assert top_k_count(0.29, 100) == 29 and top_k_count(1.0, 7) == 7
    assert select(scores, "top_k", 0.5).keep[0].tolist() == sel.keep[0].tolist()  # deterministic


def test_threshold_is_strict_and_parameters_are_checked():
    scores = [np.array([0.5, 0.50001, 0.2], np.float32)]
    assert select(scores, "threshold", 0.5).keep[0].tolist() == [False, True, False]
    for rule, bad in (("threshold", 1.0), ("threshold", -0.1), ("top_k", 0.0), ("top_k", 1.5)):
        with pytest.raises(ValueError, match="must lie in|fraction"):
            select(scores, rule, bad)
    with pytest.raises(ValueError, match="keeps no sample of 3 \\(highest score 0.5000\\)"):
        select(scores, "threshold", 0.6)
    with pytest.raises(ValueError, match="NaN"):
        select([np.array([np.nan], np.float32)], "top_k", 0.5)


# --- curated export through the command line -----------------------------------------------


def test_export_keeps_exactly_the_selected_samples(scored_run, tmp_path):
    fleet, run = scored_run
    out = tmp_path / "export"
    assert main(["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--top-k", "0.25"]) == 0
    run_scores = {k: v for k, v in np.load(run / "scores.npz").items() if k.startswith("scores/")}  # not episodes/
    n_total = sum(len(s) for s in run_scores.values())
    with np.load(out / "curated.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    assert len(arrays["scores"]) == top_k_count(0.25, n_total) == n_total // 4
    everything = np.sort(np.concatenate(list(run_scores.values())))[::-1]
    assert arrays["scores"].min() >= everything[len(arrays["scores"]) - 1]  # the highest ones, nothing else

    manifest = json.loads((out / "manifest.json").read_text())
    assert (manifest["rule"], manifest["parameter"], manifest["kept"], manifest["total"]) == (
        "top_k",
        0.25,
        len(arrays["scores"]),
        n_total,
    )
    assert manifest["model_dir"] == str((run / "model").resolve()) and manifest["command"] and manifest["created"]
    alphas = json.loads((run / "expertise.json").read_text())["alpha"]
    ids = list(arrays["demonstrator_ids"])
    for i, demo_id in enumerate(ids):
        entry = manifest["demonstrators"][demo_id]
        rows = arrays["demonstrator"] == i
        assert entry["kept"] == rows.sum() and entry["total"] == len(run_scores[f"scores/{demo_id}"])
        assert entry["alpha_hat"] == pytest.approx(alphas[demo_id])
        assert Path(entry["source_bag"]) == (fleet / demo_id).resolve()
        # the bag and the arrays hold the same samples
        rec = read_demo_bag(out / "bags" / demo_id)
        np.testing.assert_array_equal(rec.states, arrays["states"][rows])
        np.testing.assert_array_equal(rec.actions, arrays["actions"][rows])
        np.testing.assert_array_equal(rec.episodes, arrays["episode"][rows])
        np.testing.assert_array_equal(rec.steps, arrays["step"][rows])
        # and they are the demonstrator's own recorded samples
        src = read_demo_bag(fleet / demo_id)
        np.testing.assert_array_equal(src.states[arrays["source_index"][rows]], arrays["states"][rows])
    assert manifest["thresholds"]["lowest_kept_score"] == pytest.approx(float(arrays["scores"].min()))


def test_two_exports_to_one_folder_at_once_leave_one_complete_export_and_say_so(
    scored_run, tmp_path, capsys, monkeypatch
):
    """Each export writes its own staging folder: another export's, still being written, is left alone,
    and an export whose folder another one finished first is discarded with a clear error."""
    import hetero_il_ros.curation as curation

    fleet, run = scored_run
    out = tmp_path / "export"
    other = tmp_path / ".export.partial"  # what a concurrent export is writing
    other.mkdir()
    (other / "curated.npz").write_bytes(b"half written")
    args = ["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--top-k", "0.25"]
    assert main(args) == 0 and (out / "manifest.json").is_file()
    assert (other / "curated.npz").read_bytes() == b"half written"

    first = json.loads((out / "manifest.json").read_text())
    real = curation.export_curated

    def finished_first(*a, **k):  # the other export renames its folder into place while this one writes
        real(*a, **k)
        shutil.copytree(out, tmp_path / "second")

    second = tmp_path / "second"
    monkeypatch.setattr(curation, "export_curated", finished_first)
    assert main([*args[:-4], "--out", str(second), "--top-k", "0.5"]) == 2
    err = capsys.readouterr().err
    assert f"{second} was written by another process while this export ran" in err and "choose a new folder" in err
    assert json.loads((second / "manifest.json").read_text()) == first  # the other's export, as it wrote it
    assert sorted(p.name for p in tmp_path.glob(".*partial")) == [other.name]  # this one's staging removed


def test_an_export_carries_the_runs_trust_verdict_and_warns_when_it_is_untrusted(scored_run, tmp_path, capsys):
    fleet, run = scored_run
    verdict = json.loads((run / "trust.json").read_text())
    reason = "the interval of 'demo_0' is 0.00-0.49: too wide to act on"
    args = ["export", "--fleet", str(fleet), "--top-k", "0.5"]
    for trusted in (True, False):  # the same run, with either verdict
        copy = tmp_path / f"run_{trusted}"
        shutil.copytree(run, copy)
        doc = {**verdict, "trusted": trusted, "reasons": [] if trusted else [reason]}
        (copy / "trust.json").write_text(json.dumps(doc))
        before = (copy / "trust.json").read_bytes()
        assert main([*args, "--run", str(copy), "--out", str(tmp_path / f"export_{trusted}")]) == 0
        err = capsys.readouterr().err
        assert json.loads((tmp_path / f"export_{trusted}" / "manifest.json").read_text())["trust"] == doc
        assert ("UNTRUSTED" in err) is not trusted
        if not trusted:
            assert reason in err and "manifest.json" in err
        assert (copy / "trust.json").read_bytes() == before


def test_export_threshold_and_scored_bags(scored_run, tmp_path):
    fleet, run = scored_run
    out = tmp_path / "export"
    args = ["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--threshold", "0.5"]
    assert main([*args, "--scored-bags"]) == 0
    run_scores = {k: v for k, v in np.load(run / "scores.npz").items() if k.startswith("scores/")}  # not episodes/
    with np.load(out / "curated.npz") as npz:
        assert len(npz["scores"]) == sum(int((s > 0.5).sum()) for s in run_scores.values())
        assert (npz["scores"] > 0.5).all()
    for key, s in run_scores.items():
        demo_id = key.removeprefix("scores/")
        with AnyReader([out / "scored" / demo_id]) as reader:
            conn = next(c for c in reader.connections if c.topic == SCORE_TOPIC)
            got = np.array(
                [reader.deserialize(raw, c.msgtype).score for c, _, raw in reader.messages(connections=[conn])]
            )
        np.testing.assert_array_equal(got, s)  # NaN row dropped: scores line up with the run's, in order
    assert not list(tmp_path.glob(".*partial"))


# --- report ----------------------------------------------------------------------------------


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.sources: list[str] = []
        self.headings: list[str] = []
        self._in_h2 = False

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.sources.append(dict(attrs)["src"])
        self._in_h2 = tag == "h2"

    def handle_data(self, data):
        if self._in_h2:
            self.headings.append(data)
            self._in_h2 = False


def parse_report(path: Path) -> _Images:
    parser = _Images()
    parser.feed(path.read_text())
    for src in parser.sources:
        prefix = "data:image/png;base64,"
        assert src.startswith(prefix)
        assert base64.b64decode(src[len(prefix) :]).startswith(PNG)
    return parser


def test_report_renders_every_figure_and_learning_curves_only_when_given(scored_run, tmp_path):
    fleet, run = scored_run
    base = ["report", "--fleet", str(fleet), "--run", str(run)]
    assert main([*base, "--out", str(tmp_path / "plain.html")]) == 0
    plain = parse_report(tmp_path / "plain.html")
    assert len(plain.sources) == 4
    assert plain.headings == [
        "Estimated expertise",
        "Scores per demonstrator",
        "Scores along episodes",
        "EM restarts",
        "Alignment",
    ]
    text = (tmp_path / "plain.html").read_text()
    assert "α true" in text and "answer (ground truth)" in text  # a simulated fleet: the truth is beside
    asked = json.loads((run / "model" / "model.json").read_text())["alignment_queries"]
    checks = sum(q["represents"] > 0 for q in asked)
    assert checks == 10 and text.count("label check (drawn at random)") == checks  # 5 of each label
    assert text.count("orientation (confident)") == len(asked) - checks
    assert "Label checks: of 5 samples drawn at random from those called optimal, about " in text
    trust = json.loads((run / "trust.json").read_text())
    verdict = text.split("<div class='verdict ", 1)[1].split("</div>", 1)[0]
    assert verdict.startswith("bad' id='verdict'><p class='bad'><b>UNTRUSTED</b>") and not trust["trusted"]  # tiny fit
    assert "Do not act on α̂" in verdict and "EM restarts passed" in verdict and "held-out test" in verdict
    assert all(html.escape(r) in verdict for r in trust["reasons"])
    assert ("id='cautions'" in verdict) == bool(trust["cautions"])
    assert all(html.escape(c) in verdict for c in trust["cautions"])
    for low, high in trust["intervals"].values():  # the interval column, as trust.json has it
        assert f"<td>{low:.3f}–{high:.3f}</td>" in text
    with np.load(run / "scores.npz") as npz:  # the episode table: one row per episode, best mean f first
        means = sorted(
            (float(npz[f"scores/{d}"][npz[f"episodes/{d}"] == e].mean()), d, int(e))
            for d in trust["intervals"]
            for e in np.unique(npz[f"episodes/{d}"])
        )[::-1]
    rows = text.split("<table id='episodes'>", 1)[1].split("</table>", 1)[0].split("<tr>")[2:]
    assert len(rows) == len(means) and "onclick='sortTable(this)'" in text
    assert (
        rows[0].startswith(f"<td>{means[0][1]}</td><td>{means[0][2]}</td>") and f"<td>{means[0][0]:.3f}</td>" in rows[0]
    )

    for cautions in (["the order of 'demo_0' & 'demo_1' is not supported"], None):  # None: a run from before cautions
        copy = tmp_path / f"run_{cautions is None}"
        shutil.copytree(run, copy)
        doc = {k: v for k, v in trust.items() if k != "cautions"} | ({} if cautions is None else {"cautions": cautions})
        (copy / "trust.json").write_text(json.dumps(doc))
        assert main(["report", "--fleet", str(fleet), "--run", str(copy), "--out", str(copy / "r.html")]) == 0
        shown = (copy / "r.html").read_text().split("<div class='verdict ", 1)[1].split("</div>", 1)[0]
        expected = "" if cautions is None else f"<li>{html.escape(cautions[0])}</li>"
        assert ("id='cautions'" in shown) == (cautions is not None) and expected in shown

    curves = {"episode return": [[i * 100, float(i)] for i in range(20)], "actor loss": [[0, 2.0], [100, 1.0]]}
    (tmp_path / "curves.json").write_text(json.dumps(curves))
    assert main([*base, "--out", str(tmp_path / "full.html"), "--learning-curves", str(tmp_path / "curves.json")]) == 0
    full = parse_report(tmp_path / "full.html")
    assert len(full.sources) == 5 and full.headings[-1] == "Trainer learning curves"


def test_a_report_asked_to_replace_a_folder_says_so_and_writes_nothing(scored_run, tmp_path, capsys):
    fleet, run = scored_run
    folder = tmp_path / "reports"
    folder.mkdir()
    assert main(["report", "--fleet", str(fleet), "--run", str(run), "--out", str(folder)]) == 2
    assert f"hetero-il report: {folder} is a folder, not a file: name the file to write" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [folder] and not any(folder.iterdir())  # no temporary file left beside it


def test_report_from_a_stage1_result(tmp_path, fast_config):
    from dataclasses import replace

    from hetero_il_ros.core.alignment import GroundTruthOracle
    from hetero_il_ros.core.em import fit_stage1
    from hetero_il_ros.report import ReportData, write_report

    dataset, truth, _ = synthetic_fleet([0.2, 0.8], samples=400, separation=6.0, seed=0)
    result = fit_stage1(dataset, replace(fast_config, restarts=1, epochs=10), query=GroundTruthOracle(dataset, truth))
    rows = [np.arange(len(d)) for d in dataset]
    data = ReportData.from_result(result, [r // 100 for r in rows], [r % 100 for r in rows])
    write_report(tmp_path / "r.html", data)
    assert len(parse_report(tmp_path / "r.html").sources) == 4
    assert (tmp_path / "r.html").read_text().count("<td class='text'><span") == len(result.alignment.queries) > 0
    assert "Trust not assessed" in (tmp_path / "r.html").read_text()
    trust = assess(result, dataset)
    write_report(tmp_path / "t.html", replace(data, trust=trust))
    text = (tmp_path / "t.html").read_text()
    assert ("TRUSTED" if trust.trusted else "UNTRUSTED: ") in text and "Trust not assessed" not in text
    assert all(f"<td>{lo:.3f}–{hi:.3f}</td>" in text for lo, hi in zip(trust.low, trust.high, strict=True))
    assert "taken from" not in text  # no rival fit: no per-operator choice to show
    # a run whose expert weighed two fits per operator (core/rival.py) shows what each α̂ was taken from
    entry = {"asked": 5, "consensus_right": 1, "mixture_right": 4, "consensus_alpha": 0.9, "mixture_alpha": 0.4}
    entry |= {"alpha": 0.5, "kept": "1/5 consensus, 4/5 mixture"}
    contested = {"fits": ["consensus", "mixture"], "operators": {"demo_0": entry}}
    choice = {"per_operator": {**contested, "reason": "weighed 'demo_0' 1/5 consensus"}}
    write_report(tmp_path / "c.html", replace(data, trust=trust, model_choice=choice))
    text = (tmp_path / "c.html").read_text()
    assert "<p>weighed &#x27;demo_0&#x27; 1/5 consensus.</p>" in text
    head = "<th>consensus labels right</th><th>mixture labels right</th><th>consensus α̂</th><th>mixture α̂</th>"
    assert f"{head}<th>α̂ kept</th><th>taken from</th>" in text
    row = "<tr><td>demo_0</td><td>5</td><td>1</td><td>4</td><td>0.900</td><td>0.400</td><td>0.500</td>"
    assert f"{row}<td class='text'>1/5 consensus, 4/5 mixture</td></tr>" in text
    quiet = {"per_operator": {"operators": {}, "reason": "no sample was contested"}}  # a rival that agreed
    write_report(tmp_path / "q.html", replace(data, trust=trust, model_choice=quiet))
    text = (tmp_path / "q.html").read_text()
    assert "<p>no sample was contested.</p>" in text and "taken from" not in text


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda p: p.unlink(), "trust.json is missing"),
        (lambda p: p.write_text('{"trusted": true, "reasons": [], "level": 0.9, "intervals": {}}'), "KeyError"),
        (lambda p: p.write_text("not json"), "not a trust verdict"),
    ],
)
def test_a_run_without_a_valid_trust_verdict_is_refused(scored_run, tmp_path, capsys, damage, needle):
    fleet, run = scored_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    damage(copy / "trust.json")
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert main(["report", "--fleet", str(fleet), "--run", str(copy), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err
    assert str(copy / "trust.json") in err and needle in err
    assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before
    assert not (tmp_path / "r.html").exists()


# --- command-line errors -------------------------------------------------------------------


def test_cli_errors_name_the_bad_input(scored_run, tmp_path, capsys):
    fleet, run = scored_run
    (tmp_path / "exists").mkdir()
    (tmp_path / "bad.json").write_text("[1, 2]")
    (tmp_path / "half_run" / "model").mkdir(parents=True)
    (tmp_path / "half_run" / "model" / "model.json").write_text("{}")
    other = write_fleet(tmp_path / "other", alphas=(0.3, 0.7), samples=120)
    export = ["export", "--fleet", str(fleet), "--run", str(run)]
    report = ["report", "--fleet", str(fleet), "--run", str(run), "--out", str(tmp_path / "r.html")]
    cases = [
        (
            [
                "export",
                "--fleet",
                str(tmp_path / "nope"),
                "--run",
                str(run),
                "--out",
                str(tmp_path / "o"),
                "--top-k",
                "0.1",
            ],
            "nope",
        ),
        (
            [
                "export",
                "--fleet",
                str(fleet),
                "--run",
                str(tmp_path / "norun"),
                "--out",
                str(tmp_path / "o"),
                "--top-k",
                "0.1",
            ],
            "norun",
        ),
        (
            [
                "export",
                "--fleet",
                str(fleet),
                "--run",
                str(tmp_path / "half_run"),
                "--out",
                str(tmp_path / "o"),
                "--top-k",
                "0.1",
            ],
            "scores.npz",
        ),
        (
            ["export", "--fleet", str(other), "--run", str(run), "--out", str(tmp_path / "o"), "--top-k", "0.1"],
            "not the same fleet",
        ),
        ([*export, "--out", str(tmp_path / "exists"), "--top-k", "0.1"], "exists"),
        ([*export, "--out", str(tmp_path / "o"), "--top-k", "1.5"], "fraction"),
        ([*export, "--out", str(tmp_path / "o"), "--threshold", "1.0"], "threshold"),
        ([*export, "--out", str(tmp_path / "o"), "--top-k", "0.0001"], "keeps no sample"),
        ([*export, "--out", str(tmp_path / "o")], "nothing to export"),
        ([*report, "--learning-curves", str(tmp_path / "bad.json")], "bad.json"),
        ([*report, "--learning-curves", str(tmp_path / "missing.json")], "missing.json"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert needle in err and err.startswith(f"hetero-il {argv[0]}: "), (argv, err)
    assert not (tmp_path / "o").exists() and not list(tmp_path.glob(".*partial"))
    with pytest.raises(SystemExit) as exit_info:  # argparse: the two rules exclude each other
        main([*export, "--out", str(tmp_path / "o"), "--top-k", "0.1", "--threshold", "0.5"])
    assert exit_info.value.code == 2 and "not allowed with" in capsys.readouterr().err
