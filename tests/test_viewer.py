"""The live view (hetero_il_ros/viewer.py): Rerun recordings of real fits, read back with rerun's own RrdReader."""

from __future__ import annotations

import dataclasses
import json
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun_cli
from rerun.chunk import RrdReader
from test_curation import write_fleet

from hetero_il_ros.app.settings import ViewerSettings
from hetero_il_ros.bag_io.reader import read_demo_bag
from hetero_il_ros.cli import EXIT_USAGE, main
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.samples import Samples
from hetero_il_ros.core.synthetic import synthetic_fleet
from hetero_il_ros.core.trust import assess
from hetero_il_ros.viewer import APPLICATION_ID, DEFAULT_RECORDING, FleetView, ViewerError, open_viewer

# the viewer/server binary of the rerun-sdk wheel itself (its `rerun` script runs it as a child, which a
# signal to the script would leave running)
RERUN = Path(rerun_cli.__file__).parent / "rerun"
SCORE = ["score", "--restarts", "1", "--epochs", "10", "--lr", "1e-3", "--batch-size", "300", "--accept-untrusted"]


def rerun_settings(out: Path | str = "", url: str = "") -> ViewerSettings:
    return ViewerSettings(viewer="rerun", viewer_out=str(out), viewer_url=url)


def read_recording(path: Path) -> tuple[tuple[str, str], dict[str, list[dict]]]:
    """((application id, recording id), {entity path: its rows, each {column: value}}), every row of the file."""
    reader = RrdReader(path)
    (store,) = reader.recordings()
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            column = batch.column(name)
            if pa.types.is_timestamp(column.type):
                column = column.cast(pa.int64())  # nanoseconds, as the bags stamp them
            columns[name] = column.to_pylist()
        rows[chunk.entity_path] += [
            dict(zip(columns, values, strict=True)) for values in zip(*columns.values(), strict=True)
        ]
    return (store.application_id, store.recording_id), dict(rows)


def series(rows: list[dict], index: str) -> tuple[list[int], list[float]]:
    """A scalar entity's (index values, values), in index order."""
    ordered = sorted(rows, key=lambda r: r[index])
    return [r[index] for r in ordered], [r["Scalars:scalars"][0] for r in ordered]


def text(rows: list[dict]) -> str:
    (row,) = rows
    return row["TextDocument:text"][0]


@pytest.fixture(scope="module")
def fit(tmp_path_factory):
    """A fit of the paper's model streamed to a recording: (result, trust, progress events, bag stamps, rrd)."""
    out = tmp_path_factory.mktemp("viewer") / "fit.rrd"
    dataset, _, _ = synthetic_fleet([0.2, 0.5, 0.85], samples=300, separation=6.0, seed=1, episode_length=50)
    # pool = sample: every sample its own score (pooled scores are constant over an episode)
    config = Stage1Config(model="paper", pool="sample", lr=1e-3, batch_size=300, epochs=10, restarts=2, workers=1)
    stamps = {d.demonstrator_id: 5_000_000_000 + 20_000_000 * np.arange(len(d)) for d in dataset}
    dataset = FleetDataset.from_samples(
        {d.demonstrator_id: Samples.of(**{**d.record(), "stamps_ns": stamps[d.demonstrator_id]}) for d in dataset}
    )
    viewer = open_viewer(rerun_settings(out), None, FleetView.of(dataset), "run-1")
    events = []

    def progress(event) -> None:
        events.append(event)
        viewer.on_progress(event)

    result = fit_stage1(dataset, config, progress=progress)
    trust = assess(result, dataset)
    viewer.on_result(result, trust)
    assert viewer.close() == out
    return dataset, result, trust, events, stamps, out


def test_the_recording_holds_the_fit_epoch_by_epoch(fit):
    dataset, result, _, events, _, out = fit
    ids, rows = read_recording(out)
    assert ids == (APPLICATION_ID, "run-1")
    assert [p.name for p in out.parent.iterdir()] == [out.name]  # the temporary file was renamed, none is left
    assert len(events) == 2 * 10
    for restart in result.restarts:
        run = f"paper/restart_{restart.restart}"
        epochs, log_likelihood = series(rows[f"/stage1/log_likelihood/{run}"], "epoch")
        assert epochs == list(range(1, 11))
        assert log_likelihood == [-loss for loss in restart.loss_curve]  # what the fit itself recorded
        for i, demo_id in enumerate(dataset.ids):
            _, alpha = series(rows[f"/stage1/alpha/{run}/{demo_id}"], "epoch")
            # the fit's trajectory: the initial α̂, then one value per E-step (every e_step_every epochs)
            assert [alpha[e - 1] for e in (5, 10)] == [step[i] for step in restart.alpha_trajectory[1:]]
    # fit_epoch: every epoch of the fit once, in the order they ran
    counted = sorted(r["fit_epoch"] for k, v in rows.items() if k.startswith("/stage1/log_likelihood/") for r in v)
    assert counted == list(range(1, 21))


def test_the_recording_holds_expertise_intervals_and_every_score_on_the_bag_timeline(fit):
    dataset, result, trust, _, stamps, out = fit
    _, rows = read_recording(out)
    for i, d in enumerate(dataset):
        for name, want in (("alpha", result.alpha), ("low", trust.low), ("high", trust.high)):
            assert series(rows[f"/expertise/{d.demonstrator_id}/{name}"], "revision") == ([1], [float(want[i])])
        logged = {}
        for ep in np.unique(d.episodes):
            ep_rows = rows[f"/scores/{d.demonstrator_id}/episode_{ep}"]
            assert {r["stamp"] for r in ep_rows} == set(stamps[d.demonstrator_id][d.episodes == ep].tolist())
            logged |= {r["sample"]: (r["stamp"], r["Scalars:scalars"][0]) for r in ep_rows}
        assert sorted(logged) == list(range(len(d)))
        assert [logged[k][1] for k in range(len(d))] == result.scores[i].astype(np.float64).tolist()
        assert [logged[k][0] for k in range(len(d))] == stamps[d.demonstrator_id][d.source_index].tolist()
    (bars,) = rows["/expertise/alpha"]
    assert bars["BarChart:values"][0]["buffer"] == result.alpha.tolist()
    summary = text(rows["/expertise/summary"])
    best = int(np.argmax(result.alpha))
    assert f"| 1 | {result.ids[best]} | {result.alpha[best]:.3f} | {trust.low[best]:.3f}–{trust.high[best]:.3f} |" in (
        summary
    )
    assert ("TRUSTED" if trust.trusted else "UNTRUSTED") in summary
    ranking = text(rows["/scores/episodes"]).splitlines()[3:]
    means = [float(line.split("|")[4]) for line in ranking]
    assert len(ranking) == sum(len(np.unique(d.episodes)) for d in dataset) and means == sorted(means, reverse=True)


def test_a_flip_logs_the_second_result_and_its_scores_as_revision_2(tmp_path):
    from hetero_il_ros.core.alignment import AlignmentOutcome

    dataset, _, _ = synthetic_fleet([0.2, 0.8], samples=250, separation=6.0, seed=0, episode_length=50)
    result = fit_stage1(dataset, Stage1Config(model="paper", lr=1e-3, batch_size=250, epochs=5, restarts=1))
    viewer = open_viewer(rerun_settings(tmp_path / "r.rrd"), None, FleetView.of(dataset))
    viewer.on_result(result, assess(result, dataset))
    viewer.on_result(result, assess(result, dataset))  # unchanged: no second copy of the scores
    result.apply_alignment(AlignmentOutcome("flipped"))
    viewer.on_result(result, trust := assess(result, dataset))
    viewer.close()
    _, rows = read_recording(tmp_path / "r.rrd")
    revisions, alpha = series(rows["/expertise/demo_0/alpha"], "revision")
    assert revisions == [1, 2, 3] and alpha[0] == alpha[1] != alpha[2] == float(result.alpha[0])
    assert series(rows["/expertise/demo_0/high"], "revision")[1][-1] == float(trust.high[0])
    flipped = [r for r in rows["/scores/demo_1/episode_0"] if r["revision"] == 3]
    assert len(rows["/scores/demo_1/episode_0"]) == 2 * 50 and len(flipped) == 50
    assert [r["Scalars:scalars"][0] for r in sorted(flipped, key=lambda r: r["sample"])] == (
        result.scores[1][:50].astype(np.float64).tolist()
    )
    assert "stamp" not in rows["/scores/demo_1/episode_0"][0]  # not read from bags: the sample index only


def test_an_old_recording_is_replaced_only_when_the_new_one_is_complete(tmp_path):
    dataset, _, _ = synthetic_fleet([0.3, 0.7], samples=100, seed=0)
    path = tmp_path / "run.rrd"
    open_viewer(rerun_settings(path), None, FleetView.of(dataset), "old").close()
    old = path.read_bytes()
    viewer = open_viewer(rerun_settings(path), None, FleetView.of(dataset), "new")
    assert path.read_bytes() == old  # a reader meanwhile sees the finished old recording
    assert len(list(tmp_path.iterdir())) == 2  # the new one is written beside it, under a temporary name
    viewer.close()
    assert read_recording(path)[0] == (APPLICATION_ID, "new") and list(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("fleet.yaml", b"version: 1\n", "ending in .rrd"),
        ("bag.rrd", b"\x89MCAP0\r\n", "exists and is not a Rerun recording: it is never replaced"),
        ("folder.rrd", None, "is a folder"),
    ],
)
def test_a_path_that_is_no_recording_is_refused_and_left_as_it_was(tmp_path, name, content, message):
    dataset, _, _ = synthetic_fleet([0.3, 0.7], samples=100, seed=0)
    path = tmp_path / name
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    with pytest.raises(ViewerError, match=message):
        open_viewer(rerun_settings(path), None, FleetView.of(dataset))
    assert path.is_dir() if content is None else path.read_bytes() == content
    assert len(list(tmp_path.iterdir())) == 1  # no temporary file either


def test_unknown_viewers_missing_paths_and_a_missing_sdk_are_clear_errors(tmp_path, monkeypatch):
    fleet = FleetView.of(synthetic_fleet([0.3, 0.7], samples=100, seed=0)[0])
    assert open_viewer(ViewerSettings(), tmp_path, fleet) is None
    with pytest.raises(ViewerError, match=r"'foxglove' is not one of \('none', 'rerun'\)"):
        open_viewer(dataclasses.replace(rerun_settings(), viewer="foxglove"), tmp_path, fleet)
    with pytest.raises(ViewerError, match="needs a path for its recording: give viewer_out"):
        open_viewer(rerun_settings(), None, fleet)
    for url in ("localhost:9876", "http://127.0.0.1:9876/proxy"):
        with pytest.raises(ViewerError, match=f"viewer_url '{url}': invalid endpoint"):
            open_viewer(rerun_settings(tmp_path / "x.rrd", url=url), None, fleet)
    monkeypatch.setitem(sys.modules, "rerun", None)  # as on a machine without the optional rerun-sdk
    with pytest.raises(ViewerError, match="rerun-sdk, which is not installed: .*requirements-viewer.txt"):
        open_viewer(rerun_settings(tmp_path / "x.rrd"), None, fleet)
    assert list(tmp_path.iterdir()) == []


def test_score_writes_the_recording_of_a_bag_fleet_beside_the_run(tmp_path, capsys):
    fleet = write_fleet(tmp_path / "fleet")
    out = tmp_path / "run"
    assert main([*SCORE, "--fleet", str(fleet), "--out", str(out), "--viewer", "rerun"]) == 0
    assert f"wrote {out / DEFAULT_RECORDING} (open it with: rerun {out / DEFAULT_RECORDING})" in capsys.readouterr().err
    _, rows = read_recording(out / DEFAULT_RECORDING)
    expertise = json.loads((out / "expertise.json").read_text())["alpha"]
    intervals = json.loads((out / "trust.json").read_text())["intervals"]
    saved = np.load(out / "scores.npz")
    meta = json.loads((out / "model" / "model.json").read_text())
    model = meta["model"]
    rival = "rival" in (meta["model_choice"] or {})  # the choice says why a rival was trained
    for demo_id, alpha in expertise.items():
        assert series(rows[f"/expertise/{demo_id}/alpha"], "revision")[1] == [alpha]
        assert [series(rows[f"/expertise/{demo_id}/{b}"], "revision")[1][0] for b in ("low", "high")] == (
            intervals[demo_id]
        )
        bag = read_demo_bag(fleet / demo_id)
        finite = np.isfinite(bag.states).all(axis=1)  # the NaN row write_fleet puts in is not scored
        logged = sorted(
            (r for k, v in rows.items() if k.startswith(f"/scores/{demo_id}/") for r in v), key=lambda r: r["sample"]
        )
        assert [r["stamp"] for r in logged] == bag.stamps_ns[finite].tolist()
        assert [r["Scalars:scalars"][0] for r in logged] == saved[f"scores/{demo_id}"].astype(np.float64).tolist()
    # auto fits the paper's restarts and the consensus folds, each on its own entities, folds with no α̂;
    # and the mixture model where the fit it keeps is untrusted and an expert answers (its rival)
    mixture = {"mixture"} if rival else set()
    entities = {
        prefix: {k.split("/")[3] for k in rows if k.startswith(f"/stage1/{prefix}/")}
        for prefix in ("log_likelihood", "alpha")
    }
    assert entities == {"log_likelihood": {"paper", "consensus"} | mixture, "alpha": {"paper"} | mixture}
    assert model in ("paper", "consensus") + (("mixture",) if rival else ())


def test_score_refuses_to_write_the_recording_over_an_input(tmp_path, capsys):
    fleet = write_fleet(tmp_path / "fleet")
    bag = next((fleet / "demo_0").glob("*.mcap"))
    target = bag.with_suffix(".rrd")
    bag.rename(target)  # a bag under the recording's name: still an input, never replaced
    before = target.read_bytes()
    assert main([*SCORE, "--fleet", str(fleet), "--viewer", "rerun", "--viewer-out", str(target)]) == EXIT_USAGE
    assert "exists and is not a Rerun recording: it is never replaced" in capsys.readouterr().err
    assert target.read_bytes() == before
    assert main([*SCORE, "--fleet", str(fleet), "--viewer", "rerun"]) == EXIT_USAGE
    assert "needs a path for its recording" in capsys.readouterr().err


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def rerun_server(received: Path) -> Iterator[str]:
    """rerun's own gRPC server on a free local port, saving what it receives to `received`: its url, while it runs."""
    port = free_port()
    log_path = received.with_suffix(".log")
    with log_path.open("w") as log:
        server = subprocess.Popen(
            [str(RERUN), "--bind", "127.0.0.1", "--port", str(port), "--save", str(received)], stdout=log, stderr=log
        )
        try:
            deadline = time.monotonic() + 30
            while "Listening for gRPC" not in log_path.read_text():
                assert server.poll() is None and time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.1)
            yield f"rerun+http://127.0.0.1:{port}/proxy"
        finally:
            server.send_signal(signal.SIGINT)  # how the server is meant to stop: it finishes the file it saves
            server.wait(10)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # what a receiving server saves: a stream, no index
def test_a_running_viewer_receives_the_fit_as_it_trains(tmp_path):
    """`--viewer-url`: the recording also streams to a viewer; here rerun's own server, saving what it receives."""
    received = tmp_path / "received.rrd"
    with rerun_server(received) as url:
        args = ["--synthetic", "general", "--samples", "300", "--model", "paper", "--viewer", "rerun"]
        assert main([*SCORE, *args, "--viewer-out", str(tmp_path / "run.rrd"), "--viewer-url", url]) == 0
    _, sent = read_recording(tmp_path / "run.rrd")
    _, got = read_recording(received)

    def content(rows: dict[str, list[dict]]) -> dict[str, list[str]]:
        """Each entity's rows without their ids, in a fixed order (the two sinks may batch them differently)."""
        return {
            k: sorted(repr({c: x for c, x in r.items() if c != "rerun.controls.RowId"}) for r in v)
            for k, v in rows.items()
        }

    assert len(sent) > 20 and content(got) == content(sent)


def test_a_viewer_url_where_nothing_listens_is_refused_before_the_fit(tmp_path, capsys):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"  # nothing listens there
    args = ["--synthetic", "general", "--viewer", "rerun", "--out", str(tmp_path / "run"), "--viewer-url", url]
    assert main([*SCORE, *args]) == EXIT_USAGE
    assert f"viewer_url '{url}': no viewer listens at 127.0.0.1:" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before anything was written; the lock's folder is gone


def test_a_viewer_that_goes_away_costs_a_warning_not_the_recording(tmp_path, fit):
    dataset, result, trust, events, _, _ = fit
    with rerun_server(tmp_path / "received.rrd") as url:
        viewer = open_viewer(rerun_settings(tmp_path / "run.rrd", url), None, FleetView.of(dataset))
    for event in events:  # the server has stopped: the fit goes on
        viewer.on_progress(event)
    viewer.on_result(result, trust)
    assert viewer.close() == tmp_path / "run.rrd"
    assert viewer.stream_error.startswith(f"the live viewer at {url} did not receive the recording: ")
    _, rows = read_recording(tmp_path / "run.rrd")
    assert series(rows["/expertise/demo_0/alpha"], "revision")[1] == [float(result.alpha[0])]
    assert len(rows["/stage1/log_likelihood/paper/restart_1"]) == 10
