"""Live view of a Stage 1 fit in Rerun (rerun-sdk): EM progress, α̂ with intervals, and every sample's
score on the bag's timeline, so a team watches a fit and browses samples by score.

An optional sink of `hetero-il score` and of the scorer node (`viewer = rerun`), with no ROS import;
rerun itself is imported only when asked for (requirements-viewer.txt: ~0.7 GB installed, which a
robot that only scores should not have to carry). The recording is written to a temporary file
beside its path and renamed over it when the sink closes, so a reader sees a finished recording or
none; it never replaces a file that is not a Rerun recording (a bag, a manifest: an input). Given a
`url`, the same recording also streams to a running viewer while the fit trains.

Entity paths in the recording:
  stage1/log_likelihood/<model>/restart_<r>   mean log-likelihood per sample of who recorded it
                                              (minus the training loss), after every epoch
  stage1/alpha/<model>/restart_<r>/<id>       α̂ of each operator after every epoch (E-steps move it),
                                              as trained: before the alignment verdict, which may flip it
  expertise/<id>/alpha, low, high             the final α̂ and its interval, one row per result
  expertise/alpha                             the latest α̂ of every operator, as a bar chart
  expertise/summary                           operators ranked by α̂, their intervals and the verdict
  scores/<id>/episode_<e>                     f on each scored sample of that episode
  scores/episodes                             every episode ranked by its mean score
Timelines: `epoch` (within a restart) and `fit_epoch` (every epoch in the order they ran) for the
progress; `revision` for results (a later alignment verdict publishes a second one); `sample` (the
index among the operator's scored samples) and, for fleets read from bags, `stamp` (the bag's
receive time) for the scores: scrubbing either shows every operator's score at that sample.
"""

from __future__ import annotations

import socket
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np

from hetero_il_ros.app.settings import VIEWERS, ViewerSettings
from hetero_il_ros.core.atomic import atomic_target
from hetero_il_ros.core.trust import LEVEL, Trust
from hetero_il_ros.tables import verdict_line

if TYPE_CHECKING:
    from hetero_il_ros.core.dataset import FleetDataset
    from hetero_il_ros.core.em import Stage1Progress, Stage1Result

RRD_SUFFIX = ".rrd"
RRD_MAGIC = b"RRF"  # every Rerun recording begins with it (the format version follows)
APPLICATION_ID = "hetero_il_ros"
FLUSH_TIMEOUT_S = 10.0  # longest close() waits for a live viewer to take the rest of the recording
VIEWER_PORT = 9876  # where a viewer listens when its url names no port
PROBE_TIMEOUT_S = 2.0
INSTALL_HINT = ".venv/bin/pip install -r requirements-viewer.txt (or pip install 'hetero_il_ros[viewer]')"


class ViewerError(RuntimeError):
    """The live view cannot be made as asked; the message names the path or setting and what to do."""


@dataclass(frozen=True)
class FleetView:
    """What the view shows of the fleet beside the fit; per-operator lists are aligned with `ids`."""

    ids: list[str]
    episodes: list[np.ndarray]  # the episode of each scored sample (all 0 when the fleet records none)
    stamps_ns: list[np.ndarray] | None  # the bag stamp of each scored sample; None: not read from bags

    @classmethod
    def of(cls, dataset: FleetDataset) -> FleetView:
        """The fleet's episodes, and its bag stamps when every demonstrator has them."""
        episodes = [np.zeros(len(d), np.int64) if d.episodes is None else np.asarray(d.episodes) for d in dataset]
        has_stamps = all(d.stamps_ns is not None for d in dataset)
        stamps = [np.asarray(d.stamps_ns, np.int64) for d in dataset] if has_stamps else None
        return cls(dataset.ids, episodes, stamps)


DEFAULT_RECORDING = "stage1.rrd"  # in the run's output folder, when no path is given


def recording_path(given: str, output_dir: str | Path | None) -> Path | None:
    """The recording's path: `given`, else DEFAULT_RECORDING in `output_dir` (None when there is neither)."""
    if given:
        return Path(given)
    return Path(output_dir) / DEFAULT_RECORDING if output_dir else None


def check_output(path: str | Path) -> Path:
    """`path` as a recording's destination; ViewerError when it is no .rrd name or would replace another file."""
    path = Path(path)
    if path.suffix != RRD_SUFFIX:
        raise ViewerError(f"viewer output {path}: give a file name ending in {RRD_SUFFIX} (the files `rerun` opens)")
    if path.is_dir():
        raise ViewerError(f"viewer output {path} is a folder: give a file name such as {path / DEFAULT_RECORDING}")
    if path.exists():
        with path.open("rb") as fh:
            if fh.read(len(RRD_MAGIC)) != RRD_MAGIC:
                raise ViewerError(
                    f"viewer output {path} exists and is not a Rerun recording: it is never replaced; "
                    "choose another path"
                )
    return path


def open_viewer(
    settings: ViewerSettings, output_dir: str | Path | None, fleet: FleetView, run_id: str = ""
) -> RerunViewer | None:
    """The sink that `settings` ask for, started; None for "none". ViewerError for an unknown viewer,
    a missing or bad path, or no rerun-sdk."""
    kind = settings.viewer
    if kind in ("", "none"):
        return None
    if kind != "rerun":
        raise ViewerError(f"viewer {kind!r} is not one of {VIEWERS}")
    path = recording_path(settings.viewer_out, output_dir)
    if path is None:
        raise ViewerError(
            "viewer rerun needs a path for its recording: give viewer_out (--viewer-out), or an output folder"
        )
    viewer = RerunViewer()
    viewer.start(path, fleet, run_id, settings.viewer_url)
    return viewer


class RerunViewer:
    """The sink: `start`, then `on_progress` after every epoch, `on_result` for every published result, `close`.

    Safe to call from the training thread and the caller's thread alike: every row is sent with its
    own indexes (rerun's `set_time` would be per thread)."""

    def __init__(self) -> None:
        self._rr: Any = None
        self._rec: Any = None
        self._stack = ExitStack()
        self._fleet: FleetView | None = None
        self._epochs_seen = 0
        self._revision = 0
        self._logged_scores: list[np.ndarray] | None = None
        self._url = ""
        self.path: Path | None = None
        self.stream_error = ""  # set by close() when the live viewer could not be reached

    def start(self, path: str | Path, fleet: FleetView, run_id: str = "", url: str = "") -> None:
        """Open the recording at a temporary name beside `path` (and stream it to `url`, a viewer's gRPC address)."""
        self.path = check_output(path)
        try:
            import rerun as rr
        except ImportError as err:
            raise ViewerError(f"viewer rerun needs rerun-sdk, which is not installed: {INSTALL_HINT}") from err
        live = []
        if url:
            try:
                live.append(rr.GrpcSink(url))
            except RuntimeError as err:  # rerun's word for an address it cannot use
                raise ViewerError(f"viewer_url {url!r}: {err}") from err
            _require_listening(url)
        self._rr, self._fleet, self._url = rr, fleet, url
        tmp = self._stack.enter_context(atomic_target(self.path))
        try:
            self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id or None)
            self._rec.set_sinks(rr.FileSink(tmp), *live, default_blueprint=_layout(fleet))
        except (ValueError, RuntimeError) as err:  # a file rerun cannot open
            self._stack.__exit__(type(err), err, err.__traceback__)  # the temporary file is deleted, not renamed
            raise ViewerError(f"viewer output {self.path}: rerun could not open the recording: {err}") from err
        self._rec.log("fleet", rr.TextDocument(_fleet_text(fleet), media_type=rr.MediaType.MARKDOWN), static=True)

    def on_progress(self, p: Stage1Progress) -> None:
        """One epoch of one restart (or consensus fold): its log-likelihood and, for EM, every operator's α̂.
        Ignored once closed (a node stopping while its fit still trains)."""
        rec, rr = self._rec, self._rr  # one reference: close() may run meanwhile in another thread
        if rec is None:
            return
        self._epochs_seen += 1
        indexes = [rr.TimeColumn("epoch", sequence=[p.epoch]), rr.TimeColumn("fit_epoch", sequence=[self._epochs_seen])]
        run = f"{p.model}/restart_{p.restart}"
        rec.send_columns(f"stage1/log_likelihood/{run}", indexes, rr.Scalars.columns(scalars=[-p.loss]))
        if np.isfinite(p.alpha).all():  # the consensus folds train a classifier only: no α̂ yet
            for demo_id, a in zip(self._fleet.ids, p.alpha, strict=True):
                rec.send_columns(f"stage1/alpha/{run}/{_part(demo_id)}", indexes, rr.Scalars.columns(scalars=[a]))

    def on_result(self, result: Stage1Result, trust: Trust) -> None:
        """A published result: α̂ with its intervals, and the scores when they differ from those logged."""
        if self._rec is None:
            return
        rr = self._rr
        self._revision += 1
        revision = rr.TimeColumn("revision", sequence=[self._revision])
        for demo_id, a, lo, hi in zip(result.ids, result.alpha, trust.low, trust.high, strict=True):
            for name, value in (("alpha", a), ("low", lo), ("high", hi)):
                self._rec.send_columns(
                    f"expertise/{_part(demo_id)}/{name}", [revision], rr.Scalars.columns(scalars=[value])
                )
        self._rec.log("expertise/alpha", rr.BarChart(np.asarray(result.alpha, np.float64)), static=True)
        summary = _summary_text(result, trust, self._fleet)
        self._rec.log("expertise/summary", rr.TextDocument(summary, media_type=rr.MediaType.MARKDOWN), static=True)
        if self._logged_scores is None or not all(
            np.array_equal(a, b) for a, b in zip(self._logged_scores, result.scores, strict=True)
        ):
            self._log_scores(result.scores)

    def _log_scores(self, scores: list[np.ndarray]) -> None:
        rr, fleet = self._rr, self._fleet
        for i, demo_id in enumerate(fleet.ids):
            f, episodes = np.asarray(scores[i], np.float64), fleet.episodes[i]
            for ep in np.unique(episodes):
                rows = np.flatnonzero(episodes == ep)
                indexes = [
                    rr.TimeColumn("sample", sequence=rows),
                    rr.TimeColumn("revision", sequence=np.full(len(rows), self._revision)),
                ]
                if fleet.stamps_ns is not None:
                    indexes.append(rr.TimeColumn("stamp", timestamp=fleet.stamps_ns[i][rows].astype("datetime64[ns]")))
                entity = f"scores/{_part(demo_id)}/episode_{int(ep)}"
                self._rec.send_columns(entity, indexes, rr.Scalars.columns(scalars=f[rows]))
        ranking = _episode_text(scores, fleet)
        self._rec.log("scores/episodes", rr.TextDocument(ranking, media_type=rr.MediaType.MARKDOWN), static=True)
        self._logged_scores = [np.array(s) for s in scores]

    def close(self, error: str = "") -> Path | None:
        """Finish the recording (with `error`, why the fit ended without a result, when it did) and move it
        into place; returns its path. A second call does nothing.

        A live viewer that cannot be reached does not cost the recording: the file is finished all the
        same, and why the stream failed is kept in `stream_error` for the caller to warn about."""
        if self._rec is None:
            return None
        rec, self._rec = self._rec, None
        try:
            if error:
                rec.log("stage1/failure", self._rr.TextLog(error, level="ERROR"), static=True)
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as err:  # rerun's word for a sink it could not flush: here only the gRPC one fails
            self.stream_error = f"the live viewer at {self._url} did not receive the recording: {err}"
        finally:
            rec.disconnect()
            self._stack.close()
        return self.path


def _require_listening(url: str) -> None:
    """ViewerError unless something accepts connections at `url`: rerun would otherwise retry for seconds at
    the start and again at the end, and the fit's live view would be lost without a word until then."""
    parts = urlsplit(url)  # one rerun has accepted: it names a host, and a port or none
    host, port = parts.hostname, parts.port or VIEWER_PORT
    try:
        socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S).close()
    except OSError as err:
        raise ViewerError(
            f"viewer_url {url!r}: no viewer listens at {host}:{port} ({err}): start it first (`rerun`), "
            "or leave viewer_url empty to only write the recording"
        ) from err


def _layout(fleet: FleetView) -> Any:
    """What the viewer shows on opening: a tab for the fit (on `fit_epoch`, to watch it train) and one for
    the scores (pick `stamp` or `sample` in the time panel to scrub them)."""
    import rerun.blueprint as rrb

    fit = rrb.Horizontal(
        rrb.Vertical(
            # a view's contents take `**` only at the end: hence stage1/<quantity>/<model>/<restart>
            rrb.TimeSeriesView(origin="stage1/log_likelihood", name="log-likelihood per restart"),
            rrb.TimeSeriesView(origin="stage1/alpha", name="α̂ per restart and operator (before alignment)"),
        ),
        rrb.Vertical(
            rrb.BarChartView(origin="expertise/alpha", name=f"α̂ ({', '.join(fleet.ids)})"),
            rrb.TextDocumentView(origin="expertise/summary", name="expertise"),
        ),
        name="fit",
    )
    scores = rrb.Horizontal(
        rrb.Grid(*(rrb.TimeSeriesView(origin=f"scores/{_part(i)}", name=f"f of {i}, by episode") for i in fleet.ids)),
        rrb.Vertical(
            rrb.TextDocumentView(origin="scores/episodes", name="episodes by mean score"),
            rrb.TextDocumentView(origin="fleet", name="fleet"),
        ),
        column_shares=[3, 1],
        name="scores",
    )
    return rrb.Blueprint(rrb.Tabs(fit, scores), rrb.TimePanel(timeline="fit_epoch", play_state="following"))


def _part(name: str) -> str:
    """An operator id as one entity path part (fleet ids are plain names; escaped all the same)."""
    import rerun as rr

    return rr.escape_entity_path_part(name)


def _fleet_text(fleet: FleetView) -> str:
    rows = [
        f"| {demo_id} | {len(ep)} | {len(np.unique(ep))} |"
        for demo_id, ep in zip(fleet.ids, fleet.episodes, strict=True)
    ]
    timeline = "`stamp` (bag time) or `sample`" if fleet.stamps_ns is not None else "`sample`"
    return "\n".join(
        [
            "# Fleet",
            "| operator | samples | episodes |",
            "| --- | ---: | ---: |",
            *rows,
            "",
            f"Scores are under `scores/<operator>/episode_<e>`: scrub {timeline} to browse samples by score.",
        ]
    )


def _summary_text(result: Stage1Result, trust: Trust, fleet: FleetView) -> str:
    """The expertise table in markdown: operators ranked by α̂, their intervals, sample and episode counts."""
    order = sorted(range(len(result.ids)), key=lambda i: -float(result.alpha[i]))
    rows = [
        f"| {rank} | {result.ids[i]} | {result.alpha[i]:.3f} | {trust.low[i]:.3f}–{trust.high[i]:.3f} | "
        f"{len(result.scores[i])} | {len(np.unique(fleet.episodes[i]))} |"
        for rank, i in enumerate(order, 1)
    ]
    accepted = sum(r.accepted for r in result.restarts)
    return "\n".join(
        [
            f"# Expertise ({result.config.model} model)",
            f"**{verdict_line(trust.trusted, trust.reasons)}**",
            *(f"\n*Caution: {c}*" for c in trust.cautions),  # the ranks below are what it qualifies
            "",
            f"| rank | operator | α̂ | {LEVEL:.0%} interval | scored samples | episodes |",
            "| ---: | --- | ---: | --- | ---: | ---: |",
            *rows,
            "",
            f"Restarts accepted {accepted}/{len(result.restarts)}, selected {result.selected}; "
            f"alignment: {result.alignment.status}.",
        ]
    )


def _episode_text(scores: list[np.ndarray], fleet: FleetView) -> str:
    """Every episode by its mean score, best first: which to keep, which to look at."""
    rows = []
    for i, demo_id in enumerate(fleet.ids):
        for ep in np.unique(fleet.episodes[i]):
            f = np.asarray(scores[i])[fleet.episodes[i] == ep]
            rows.append((float(f.mean()), f"| {demo_id} | {int(ep)} | {len(f)} | {f.mean():.3f} |"))
    rows.sort(key=lambda r: -r[0])
    head = ["# Episodes by mean score", "| operator | episode | samples | mean f |", "| --- | ---: | ---: | ---: |"]
    return "\n".join(head + [r for _, r in rows])
