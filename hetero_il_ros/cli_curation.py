"""`hetero-il export` and `hetero-il report`: what a team acts on after `hetero-il score`.

Both read a fleet and the run folder `hetero-il score --out RUN` wrote (model/model.json,
scores.npz, expertise.json, trust.json) and check that the two belong together (same demonstrators, same
number of scored samples) before anything is written. Exit codes as in cli.py: 0 done, 2 bad
arguments or input, with a message naming the file.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import tempfile
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hetero_il_ros.app.contracts import EXIT_OK, EXIT_USAGE
from hetero_il_ros.app.output_folder import refuse_out_in_fleet
from hetero_il_ros.curation import WEIGHTS

if TYPE_CHECKING:
    from hetero_il_ros.core.trust import Trust

SCORED_DIR = "scored"
EXPORT_FORMATS = ("bags", "lerobot", "minari")


class InputError(ValueError):
    """Bad input to export/report; the message names the file."""


@dataclass(frozen=True)
class ScoringRun:
    """What `hetero-il score --out` wrote."""

    path: Path
    meta: dict  # model/model.json
    scores: dict[str, np.ndarray]
    trust: Trust  # trust.json, aligned with meta["demonstrators"]
    interval_level: float

    @property
    def model_dir(self) -> Path:
        return self.path / "model"

    def trust_document(self) -> dict:
        """trust.json as written, for an export to carry the verdict, its reasons and the intervals."""
        from hetero_il_ros.run_output import TRUST_JSON

        return json.loads((self.path / TRUST_JSON).read_text())


def load_run(run_dir: str | Path) -> ScoringRun:
    from hetero_il_ros.run_output import TRUST_JSON, read_trust

    run = Path(run_dir)
    if not run.is_dir():
        raise InputError(f"run folder {run} does not exist (give the --out folder of hetero-il score)")
    meta_path, scores_path, trust_path = run / "model" / "model.json", run / "scores.npz", run / TRUST_JSON
    for p in (meta_path, scores_path, trust_path):
        if not p.is_file():
            raise InputError(f"{p} is missing: {run} is not a complete hetero-il score output")
    try:
        meta = json.loads(meta_path.read_text())
        with np.load(scores_path) as npz:
            scores = {k.removeprefix("scores/"): npz[k] for k in npz.files if k.startswith("scores/")}
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise InputError(f"{run}: cannot read the run ({type(err).__name__}: {err})") from None
    missing_keys = [
        k for k in ("demonstrators", "alpha", "restarts", "selected_restart", "config", "alignment") if k not in meta
    ]
    if missing_keys:
        raise InputError(f"{meta_path}: no {', '.join(missing_keys)} in the model metadata")
    missing = [d for d in meta["demonstrators"] if d not in scores]
    if missing:
        raise InputError(f"{scores_path}: no scores for {', '.join(missing)}")
    try:
        trust, level = read_trust(trust_path, meta["demonstrators"])
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(
            f"{trust_path}: not a trust verdict for demonstrators {meta['demonstrators']} "
            f"({type(err).__name__}: {err}); rescore with hetero-il score --out"
        ) from err
    return ScoringRun(run, meta, scores, trust, level)


def load_scored_fleet(fleet: str | Path, run: ScoringRun, args: argparse.Namespace):
    """The fleet's dataset, its FleetRead and ground truth (None for a real fleet), checked against the run."""
    from hetero_il_ros.app.fleet_read import read_fleet_for

    dataset, read, truth = read_fleet_for(fleet, args)
    ids = run.meta["demonstrators"]
    if sorted(dataset.ids) != sorted(ids):
        raise InputError(
            f"fleet {fleet} has demonstrators {dataset.ids} but run {run.path} scored {ids}: not the same fleet"
        )
    for demo in dataset:
        n = len(run.scores[demo.demonstrator_id])
        if n != len(demo):
            raise InputError(
                f"{read.recordings[demo.demonstrator_id].path}: {len(demo)} usable samples, but run {run.path} "
                f"scored {n} for {demo.demonstrator_id!r}: the bags or the fleet settings changed since scoring; "
                "rescore"
            )
    return dataset, read, truth


def scored_demonstrators(dataset, recordings, run: ScoringRun) -> list:
    from hetero_il_ros.curation import ScoredDemonstrator

    alpha = dict(zip(run.meta["demonstrators"], run.meta["alpha"], strict=True))
    demos = []
    for d in dataset:
        demos.append(
            ScoredDemonstrator(
                **d.record(),
                demonstrator_id=d.demonstrator_id,
                scores=np.asarray(run.scores[d.demonstrator_id], np.float32),
                source_index=d.source_index,
                alpha=float(alpha[d.demonstrator_id]),
                source_bag=recordings[d.demonstrator_id].path.resolve(),
            )
        )
    return demos


def _check_scored_bags_possible(read) -> None:
    """Scored bags copy one DemoSample bag per demonstrator: say so before anything is written."""
    if read.fleet.options.generic:
        raise InputError(
            "--scored-bags writes scores beside DemoSample messages; this fleet's bags hold generic topics "
            "(state_topic/action_topic): use --top-k or --threshold (curated.npz holds every kept sample's score)"
        )
    several = [k for k, r in read.recordings.items() if len(r.parts) > 1]
    if several:
        raise InputError(f"--scored-bags takes one bag per demonstrator; {', '.join(several)} have several")


def _input_errors() -> tuple[type[Exception], ...]:
    """What bad paths and arguments raise here (InputError, FleetError are ValueErrors; missing files OSErrors)."""
    from hetero_il_ros.bag_io.reader import BagReadError

    return (ValueError, OSError, BagReadError)


def _staging_folder(out: Path) -> Path:
    """A new hidden folder beside `out` that no other export shares: two exports to one folder at once
    each write their own, and neither removes the other's."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))


def _publish(staging: Path, out: Path) -> None:
    """Rename the complete export to `out`; InputError, the export discarded, when `out` appeared while
    it ran (another export to the same folder finished first)."""
    cause = None
    if not out.exists():
        try:
            staging.rename(out)
            return
        except OSError as err:  # a folder with something in it took the name first
            if not out.exists():
                raise
            cause = err
    raise InputError(
        f"{out} was written by another process while this export ran: it is left as that process wrote it "
        "and this export is discarded; choose a new folder"
    ) from cause


def cmd_export(args: argparse.Namespace) -> int:
    """Curated subset (--top-k or --threshold) and/or scored bags (--scored-bags) of a scored fleet."""
    from hetero_il_ros.bag_io.manifest import inside
    from hetero_il_ros.bag_io.scored import write_scored_bag
    from hetero_il_ros.curation import export_curated, select
    from hetero_il_ros.progress import progress_bar

    out = Path(args.out)
    rule = "top_k" if args.top_k is not None else ("threshold" if args.threshold is not None else None)
    parameter = args.top_k if args.top_k is not None else args.threshold
    staging = None  # this export's own folder beside `out`, renamed to it when complete
    try:
        if rule is None and not args.scored_bags:
            raise InputError("nothing to export: give --top-k K or --threshold T, and/or --scored-bags")
        if rule is None and args.format != "bags":
            raise InputError(f"--format {args.format} writes the kept samples: give --top-k K or --threshold T")
        refuse_out_in_fleet(args)
        if out.exists():
            raise InputError(f"{out} already exists: refusing to write over an export; choose a new folder")
        run = load_run(args.run)
        dataset, read, _ = load_scored_fleet(args.fleet, run, args)
        if args.scored_bags:
            _check_scored_bags_possible(read)
        demos = scored_demonstrators(dataset, read.recordings, run)
        selection = select([d.scores for d in demos], rule, parameter) if rule else None
        loading = None
        staging = _staging_folder(out)
        if selection is not None:
            provenance = {
                "fleet": str(Path(args.fleet).resolve()),
                "run": str(run.path.resolve()),
                "model_dir": str(run.model_dir.resolve()),
                "alignment": run.meta["alignment"],
                "command": shlex.join(sys.argv),
                "arguments": {k: v for k, v in vars(args).items() if k != "func"},
                "trust": run.trust_document(),
            }
            with progress_bar(total=selection.kept, desc="curated bags", unit="sample") as bar:
                export_curated(staging, demos, selection, provenance, progress=bar.update, weights=args.weights)
            loading = _export_format(args, staging, out, demos, selection, run, read)
        if args.scored_bags:
            with progress_bar(desc="scored bags", unit="msg") as bar:
                for d in demos:
                    bar.set_postfix(demonstrator=d.demonstrator_id, refresh=False)
                    keys = np.stack([d.episodes, d.steps], axis=1)
                    write_scored_bag(
                        d.source_bag,
                        inside(staging / SCORED_DIR, d.demonstrator_id),
                        d.demonstrator_id,
                        d.scores,
                        keys,
                        progress=bar.update,
                    )
        _publish(staging, out)
    except _input_errors() as err:
        print(f"hetero-il export: {err}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    if not run.trust.trusted:
        print(_untrusted_export_warning(run), file=sys.stderr)
    if selection is not None:
        print(f"kept {selection.kept} of {dataset.num_samples} samples ({rule} {parameter})")
    if loading:
        print(f"load it with: {loading}")
    print(f"wrote {out}" + (f" (scored bags in {out / SCORED_DIR})" if args.scored_bags else ""))
    return EXIT_OK


def _untrusted_export_warning(run: ScoringRun) -> str:
    """What a user exporting from an untrusted run must know: the scores that chose the samples are not
    supported by the fit, and the manifest says so (its `trust` field), so a later reader sees it too."""
    return (
        f"UNTRUSTED: the run {run.path} was marked untrusted ({'; '.join(run.trust.reasons)}); the samples were "
        "chosen by scores the fit cannot support. The export's manifest.json records this under 'trust'. "
        "Check the operators against a few known episodes, or score a larger fleet, before training on it."
    )


def _export_format(args: argparse.Namespace, staging: Path, out: Path, demos, selection, run: ScoringRun, read):
    """OUT/lerobot or OUT/minari beside the native files, for --format lerobot | minari; how to load it."""
    from hetero_il_ros.progress import progress_bar

    if args.format == "lerobot":
        from hetero_il_ros.curation import kept_runs
        from hetero_il_ros.lerobot_export import LEROBOT_DIR, export_lerobot

        trust = run.trust_document()
        episodes = sum(len(kept_runs(d, k)) for d, k in zip(demos, selection.keep, strict=True))
        with progress_bar(total=episodes, desc="lerobot episodes", unit="episode") as bar:
            export_lerobot(staging, demos, selection, args.weights, trust, {}, out.name, progress=bar.update)
        return f"LeRobotDataset('hetero_il/{out.name}', root='{out / LEROBOT_DIR}')"
    elif args.format == "minari":
        from hetero_il_ros.minari_export import MINARI_DIR, export_minari

        env_id = args.env or read.fleet.recording.get("env_id")
        if not env_id:
            raise InputError("--format minari needs the gymnasium task: the fleet does not name one, pass --env")
        description = f"samples of fleet {args.fleet} kept by hetero-il export ({selection.rule} {selection.parameter})"
        dataset_id = export_minari(staging, demos, selection, args.weights, env_id, out.name, description)
        return f"MINARI_DATASETS_PATH={out / MINARI_DIR} ... minari.load_dataset('{dataset_id}')"
    return None


def cmd_report(args: argparse.Namespace) -> int:
    """One self-contained HTML page: expertise, scores, EM restarts, alignment (and learning curves if given)."""
    from hetero_il_ros.report import write_report

    try:
        refuse_out_in_fleet(args)
        curves = load_learning_curves(args.learning_curves) if args.learning_curves else None
        run = load_run(args.run)
        dataset, read, truth = load_scored_fleet(args.fleet, run, args)
        sources = {"fleet": str(args.fleet), "run": str(args.run)}
        skipped = [s.as_dict() for s in read.skipped]
        data = report_data(dataset, truth, run, sources, skipped, read.fleet.recording.get("env_id"))
        path = write_report(args.out, data, learning_curves=curves)
    except _input_errors() as err:
        print(f"hetero-il report: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote {path}")
    return EXIT_OK


def report_data(dataset, truth, run: ScoringRun, sources: dict[str, str], skipped=(), env_id=None):
    """ReportData from a saved run, with the alignment queries and answers it saved;
    `env_id` (a simulated fleet's task) adds clips of the best- and worst-scored episodes."""
    from hetero_il_ros.report import ReportData

    meta, config = run.meta, run.meta["config"]
    ids = dataset.ids
    scores = [np.asarray(run.scores[i], np.float32) for i in ids]
    alpha = dict(zip(meta["demonstrators"], meta["alpha"], strict=True))
    queries, answers, source = _alignment_queries(dataset, meta)
    return ReportData(
        ids=ids,
        alpha=np.array([alpha[i] for i in ids]),
        scores=scores,
        episodes=[d.episodes for d in dataset],
        steps=[d.steps for d in dataset],
        restarts=meta["restarts"],
        selected_restart=meta["selected_restart"],
        dispersion_eps=config["dispersion_eps"],
        min_heldout_t=config["min_heldout_t"],
        alignment_status=meta["alignment"],
        queries=queries,
        answers=answers,
        answers_source=source,
        true_alpha=truth.realised_alphas(dataset) if truth is not None else None,
        labels=truth.aligned(dataset) if truth is not None else None,
        sources=sources,
        skipped=list(skipped),
        trust=_aligned_trust(run, ids),
        interval_level=run.interval_level,
        homogeneity=meta["homogeneity"],
        pooled=meta["pooled"],
        model_choice=meta.get("model_choice"),
        **(_episode_clips(dataset, scores, env_id) if env_id else {}),
    )


MIN_CLIP_STEPS = 20  # shorter episodes are not shown as clips


def _episode_clips(dataset, scores: list[np.ndarray], env_id: str) -> dict:
    """ReportData's clips (best and worst episode by mean f), or its clip_note saying why there are none."""
    from hetero_il_ros.episode_clips import ClipError, render_gif

    episodes = []  # (mean f, demonstrator index, rows of the episode in step order)
    for i, d in enumerate(dataset):
        ep, st = d.episodes, d.steps
        for e in np.unique(ep):
            rows = np.flatnonzero(ep == e)
            if len(rows) >= MIN_CLIP_STEPS:
                episodes.append((float(scores[i][rows].mean()), i, rows[np.argsort(st[rows], kind="stable")]))
    if len(episodes) < 2:
        return {"clip_note": f"no two episodes of {MIN_CLIP_STEPS} steps or more"}
    episodes.sort(key=lambda x: x[0])
    clips = []
    for label, (mean, i, rows) in (("best", episodes[-1]), ("worst", episodes[0])):
        d = list(dataset)[i]
        gaps = np.diff(d.stamps_ns[rows].astype(np.int64))
        fps = 1e9 / float(np.median(gaps[gaps > 0])) if (gaps > 0).any() else 50.0
        try:
            gif = render_gif(env_id, d.states[rows], fps)
        except ClipError as err:
            return {"clip_note": str(err)}
        episode = int(d.episodes[rows[0]])
        clips.append((f"{label}: {d.demonstrator_id}, episode {episode}, mean f {mean:.2f}", gif))
    return {"clips": clips}


def _aligned_trust(run: ScoringRun, ids: list[str]):
    """The run's Trust with its intervals in the order of `ids` (the fleet's, not necessarily the run's)."""
    order = [run.meta["demonstrators"].index(i) for i in ids]
    return replace(run.trust, low=run.trust.low[order], high=run.trust.high[order])


def _alignment_queries(dataset, meta: dict):
    """The queries the run asked and the answers it got, as model.json records them (scores and labels
    as shown, before any flip), each with its sample's state and action from the fleet."""
    from hetero_il_ros.core.alignment import AlignmentQuery

    stored = meta.get("alignment_queries") or []
    if not stored:
        return (), None, "none"
    queries = []
    for q in stored:
        d = dataset.demonstrations[dataset.index_of(q["demonstrator_id"])]
        row = int(q["index"])
        queries.append(
            AlignmentQuery(
                q["demonstrator_id"],
                row,
                d.states[row],
                d.actions[row],
                q["score"],
                q["predicted_optimal"],
                q.get("represents", 0.0),  # runs saved before label checks have none
                q.get("contested", False),  # runs saved before contested samples have none
            )
        )
    answers = meta.get("alignment_answers") or None
    return tuple(queries), answers, meta.get("alignment_answered_by", "the expert")


def load_learning_curves(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """A JSON object {curve name: [[iteration, value], ...]}, as a trainer writes its progress."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        curves = {str(name): [(int(i), float(v)) for i, v in points] for name, points in doc.items()}
    except FileNotFoundError:
        raise InputError(f"learning curves {path} do not exist") from None
    except (ValueError, TypeError, AttributeError) as err:
        raise InputError(
            f"{path}: expected a JSON object {{curve name: [[iteration, value], ...]}} ({type(err).__name__}: {err})"
        ) from None
    return curves


def add_curation_commands(sub: argparse._SubParsersAction) -> None:
    """The `export` and `report` subcommands, registered on hetero-il's subparsers."""
    p = sub.add_parser(
        "export",
        help="write the curated subset and/or scored bags of a scored fleet",
        description=cmd_export.__doc__
        + f"\n\nOUT (a new folder) gets: curated.npz, manifest.json and bags/ (one bag of kept samples per "
        f"demonstrator, with a fleet.yaml) for --top-k/--threshold; {SCORED_DIR}/<id>/ (each input bag, "
        f"unchanged, plus a SampleScore per scored sample, MCAP with zstd and CRCs) for --scored-bags; "
        "lerobot/ (a LeRobotDataset) for --format lerobot; minari/ (a Minari dataset) for --format minari.",
    )
    _add_inputs(p)
    p.add_argument("--out", required=True, help="new folder for the export (refused if it exists)")
    rule = p.add_mutually_exclusive_group()
    rule.add_argument(
        "--top-k",
        type=float,
        metavar="K",
        help="keep the fraction K (0 < K <= 1) of all samples with the highest scores, floor(K·N) samples",
    )
    rule.add_argument("--threshold", type=float, metavar="T", help="keep every sample with score > T (0 <= T < 1)")
    p.add_argument("--scored-bags", action="store_true", help="also write the scored bags into OUT/scored/")
    p.add_argument(
        "--format",
        choices=EXPORT_FORMATS,
        default="bags",
        help="besides curated.npz and bags/: lerobot writes OUT/lerobot (a LeRobotDataset, by lerobot in its own "
        "environment: make lerobot-env), minari OUT/minari (a Minari dataset of a gymnasium task)",
    )
    p.add_argument(
        "--weights",
        choices=WEIGHTS,
        default="score",
        help="each kept sample's weight for weighted cloning: its score or its operator's α̂ (default %(default)s)",
    )
    p.add_argument("--env", help="--format minari: the gymnasium task (default: the one the fleet was recorded on)")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("report", help="one self-contained HTML page on a scored fleet", description=cmd_report.__doc__)
    _add_inputs(p)
    p.add_argument("--out", required=True, help="HTML file to write (replaced atomically if it exists)")
    p.add_argument(
        "--learning-curves",
        metavar="JSON",
        help="trainer progress, {curve name: [[iteration, value], ...]}: adds a learning-curve section",
    )
    p.set_defaults(func=cmd_report)


def _add_inputs(p: argparse.ArgumentParser) -> None:
    from hetero_il_ros.bag_io.fleet_options import add_fleet_arguments

    p.add_argument("--fleet", required=True, help="folder with one bag per demonstrator, or a fleet.yaml manifest")
    p.add_argument("--run", required=True, help="the --out folder of hetero-il score (model/, scores.npz)")
    add_fleet_arguments(p)
