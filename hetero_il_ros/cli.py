"""`hetero-il`: the offline jobs from the command line (no ROS needed).

Exit codes: 0 success, 1 the job ran but its input cannot be scored (e.g. a homogeneous fleet),
2 bad arguments or unreadable input, 3 (score, pipeline) the result was written but is untrusted:
a trust check failed (the table's last line says which; trust.json keeps it) — --accept-untrusted turns
this into 0 for scripts that read the verdict themselves.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hetero_il_ros.app.contracts import EXIT_FAILED, EXIT_OK, EXIT_UNTRUSTED, EXIT_USAGE
from hetero_il_ros.app.fleet_read import read_fleet_for
from hetero_il_ros.app.settings import (
    ScorerSettings,
    ViewerSettings,
    add_accept_untrusted,
    add_arguments,
    add_stage1_arguments,
    from_args,
    stage1_config,
)
from hetero_il_ros.bag_io.fleet_options import add_fleet_arguments


def _progress_bar(config):
    """(update for each Stage1Progress, close once the fit has ended)."""
    from hetero_il_ros.progress import progress_bar, stage1_unit

    bar = progress_bar(total=config.total_epochs(), desc="Stage 1", unit="epoch")
    planned = {config.model} if config.model != "auto" else {"paper", "consensus"}

    def update(ev) -> None:
        if ev.model not in planned:  # auto fits the mixture model too when skill switches inside episodes
            planned.add(ev.model)
            bar.total += ev.restarts * ev.epochs
            bar.refresh()
        bar.update(1)
        shown = {**stage1_unit(ev.model, ev.restart, ev.restarts, ev.dispersion), "loss": f"{ev.loss:.4f}"}
        bar.set_postfix(shown, refresh=False)

    return update, bar.close


def cmd_score(args: argparse.Namespace) -> int:
    """Stage 1 on a fleet: expertise per demonstrator, scores per sample, the model."""
    from hetero_il_ros.app.output_folder import take_out_folder

    if not args.out:
        return _score(args)
    try:
        lock = take_out_folder(args, "hetero-il score")
    except ValueError as err:  # OutputFolderError, or a fleet flag outside its declaration
        print(f"hetero-il score: {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return _score(args)
    finally:
        lock.release()


def _score(args: argparse.Namespace) -> int:
    import torch

    from hetero_il_ros.bag_io.reader import BagReadError
    from hetero_il_ros.core.alignment import GroundTruthOracle
    from hetero_il_ros.core.em import fit_stage1
    from hetero_il_ros.core.errors import FleetError, NotIdentifiableError
    from hetero_il_ros.core.precision import resolve_precision
    from hetero_il_ros.core.trust import LEVEL, assess
    from hetero_il_ros.run_output import save_run
    from hetero_il_ros.tables import expertise_table, verdict_line
    from hetero_il_ros.viewer import FleetView, ViewerError, open_viewer

    torch.set_num_threads(args.torch_threads)
    try:
        config = stage1_config(args)
        dataset, truth, read = _load_fleet(args)
    except (FleetError, FileNotFoundError, ValueError, BagReadError) as err:
        print(f"hetero-il score: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(
        f"fleet: {len(dataset)} demonstrators, {dataset.num_samples} samples, "
        f"state dim {dataset.state_dim}, action dim {dataset.action_dim}",
        file=sys.stderr,
    )
    for demo_id, n in dataset.dropped.items():
        if n:
            print(f"warning: demonstrator {demo_id!r}: dropped {n} samples with NaN/inf", file=sys.stderr)
    oracle = GroundTruthOracle(dataset, truth) if (truth is not None and args.oracle) else None
    try:
        viewer = open_viewer(from_args(ViewerSettings, args), args.out, FleetView.of(dataset))
    except (ViewerError, ValueError) as err:
        print(f"hetero-il score: {err}", file=sys.stderr)
        return EXIT_USAGE
    bar, close_bar = _progress_bar(config)
    try:
        result = fit_stage1(
            dataset,
            config,
            query=oracle,
            progress=bar if viewer is None else lambda ev: (bar(ev), viewer.on_progress(ev)),
            cache_dir=Path(args.out) / "restarts" if args.out else None,
        )
        close_bar()
    except BaseException as err:  # the recording keeps what the fit showed, and why it ended
        close_bar()
        if viewer is not None:
            viewer.close(f"{type(err).__name__}: {err}")
        if not isinstance(err, NotIdentifiableError):
            raise
        print(f"hetero-il score: {err}", file=sys.stderr)
        return EXIT_FAILED
    advice = result.pooling_advice()
    if advice:
        print(f"warning: {advice}", file=sys.stderr)
    if result.alignment.advice:
        print(f"warning: {result.alignment.advice}", file=sys.stderr)
    true_alpha = truth.realised_alphas(dataset) if truth is not None else None
    trust = assess(result, dataset)
    interval = (trust.low, trust.high, LEVEL)
    print(expertise_table(result.ids, result.alpha, dataset.sizes.tolist(), true_alpha, interval))
    accepted = sum(r.accepted for r in result.restarts)
    print(
        f"model {result.config.model}: restarts accepted {accepted}/{len(result.restarts)}, "
        f"selected {result.selected}, alignment: {result.alignment.describe()}, time {result.timing['total_s']:.1f} s "
        f"({resolve_precision(result.config.precision, result.config.device)} training)"
    )
    choice = result.model_choice or {}
    if "reason" in choice:  # auto: why this model and not another
        print(f"model choice: {choice['reason']}")
    contested = choice.get("per_operator")  # the expert's answers chose between two fits
    if contested and contested["reason"] != choice.get("reason"):
        print(f"per operator: {contested['reason']}")
    print(verdict_line(trust.trusted, trust.reasons, trust.cautions))
    if viewer is not None:
        viewer.on_result(result, trust)
        print(f"wrote {viewer.close()} (open it with: rerun {viewer.path})", file=sys.stderr)
        if viewer.stream_error:
            print(f"warning: {viewer.stream_error}", file=sys.stderr)
    if args.out:
        answered_by = {"alignment_answered_by": "ground truth"} if oracle is not None else None
        save_run(
            result, args.out, answered_by, dataset=dataset, fleet=read.description() if read else None, trust=trust
        )
        print(f"wrote {args.out}/model, scores.npz, expertise.json, trust.json", file=sys.stderr)
    return EXIT_OK if trust.trusted or args.accept_untrusted else EXIT_UNTRUSTED


def _load_fleet(args: argparse.Namespace):
    """(dataset, ground truth or None, FleetRead or None for a synthetic fleet)."""
    from hetero_il_ros.core.fleet_sim import table6_alphas
    from hetero_il_ros.core.synthetic import synthetic_fleet

    if args.synthetic:
        alphas = table6_alphas(6, args.synthetic)
        dataset, truth, _ = synthetic_fleet(alphas, samples=args.samples, separation=6.0, seed=args.seed)
        return dataset, truth, None
    dataset, read, truth = read_fleet_for(args.fleet, args)
    return dataset, (truth if args.oracle else None), read


def cmd_record(args: argparse.Namespace) -> int:
    """Record a simulated fleet (one bag per demonstrator) from shipped demonstrator checkpoints."""
    from hetero_il_ros.bag_io.record import record_fleet
    from hetero_il_ros.bag_io.writer import BagExistsError
    from hetero_il_ros.core.demonstrators import DemonstratorPolicy
    from hetero_il_ros.core.fleet_sim import fleet_alphas, suboptimal_kinds, suboptimal_policies
    from hetero_il_ros.core.operators import load_calibration
    from hetero_il_ros.progress import progress_bar

    try:
        optimal = DemonstratorPolicy.load(Path(args.policies) / "optimal.safetensors")
        checkpoint = DemonstratorPolicy.load(Path(args.policies) / "suboptimal.safetensors")
        env_id = args.env or optimal.metadata.get("env_id")
        if not env_id:
            raise ValueError("the checkpoint does not name its task: pass --env")
        spec = [float(a) for a in args.alphas.split(",")] if args.alphas else args.preset
        alphas = fleet_alphas(spec, args.demonstrators)
        calibration = load_calibration(args.policies) if args.suboptimal == "per-operator" else None
        subs = suboptimal_policies(args.suboptimal, optimal, checkpoint, len(alphas), args.seed, calibration)
        with progress_bar(total=len(alphas), desc="recording", unit="demonstrator") as bar:
            out = record_fleet(
                env_id,
                optimal,
                subs,
                alphas,
                args.samples,
                args.out,
                storage=args.storage,
                seed=args.seed,
                stochastic=args.stochastic,
                mode=args.mixture,
                lapse_length=args.lapse_length,
                describe={
                    "preset": args.preset if not args.alphas else "custom",
                    "suboptimal": args.suboptimal,
                    "policies": str(args.policies),
                },
                progress=lambda i: bar.update(1),
                bag_format=args.bag_format,
                kinds=suboptimal_kinds(args.suboptimal, len(alphas), args.seed, calibration),
            )
    except (FileNotFoundError, ValueError, BagExistsError) as err:
        print(f"hetero-il record: {err}", file=sys.stderr)
        return EXIT_USAGE
    print(f"recorded {len(alphas)} demonstrators x {args.samples} samples of {env_id} into {out}")
    return EXIT_OK


def default_fleet() -> Path:
    """The shipped default fleet: in the source tree, or installed under share/ by colcon."""
    for candidate in (
        Path(__file__).resolve().parents[1] / "bags" / "default_fleet",
        Path(sys.prefix) / "share" / "hetero_il_ros" / "bags" / "default_fleet",
    ):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("the default fleet (bags/default_fleet) is not installed")


def cmd_demo(args: argparse.Namespace) -> int:
    """The embedded default: the node suite on the shipped Hopper fleet (6 operators, general test), oracle-aligned,
    with a short Stage 2 budget; prints the expertise table against the truth and the trainer's last report."""
    from hetero_il_ros.pipeline import cmd_pipeline

    try:
        fleet = default_fleet()
    except FileNotFoundError as err:
        print(f"hetero-il demo: {err}", file=sys.stderr)
        return EXIT_USAGE
    # the shipped fleet's operators recorded 8-21 episodes each, too few to pin their skill down: its
    # result is untrusted (README, Trust), which the demo shows rather than fails on
    demo = ["pipeline", "--fleet", str(fleet), "--lr", "1e-3", "--restarts", "3", "--trainer-iterations", "1"]
    demo.append("--accept-untrusted")
    return cmd_pipeline(build_parser().parse_args(demo))


BENCHMARKS = ("stage1", "stage1_synthetic", "stage1_scale", "stage2", "ingest_speed")


def cmd_benchmark(args: argparse.Namespace) -> int:
    """Run one of the benchmarks under bench/ (a source checkout only); its own --help lists its options."""
    import runpy

    script = Path(__file__).resolve().parents[1] / "bench" / f"{args.name}.py"
    if not script.is_file():
        print(f"hetero-il benchmark: {script} not found: benchmarks run from a source checkout", file=sys.stderr)
        return EXIT_USAGE
    sys.argv = [str(script), *args.rest]
    sys.path.insert(0, str(script.parent))  # as `python bench/x.py` would: its sibling modules import
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as done:
        return int(done.code or 0) if not isinstance(done.code, str) else EXIT_USAGE
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    from hetero_il_ros.core.fleet_sim import LAPSE_LENGTH, MIXTURES, SUBOPTIMAL

    parser = argparse.ArgumentParser(
        prog="hetero-il", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "score", help="Stage 1: estimate expertise and score every sample", description=cmd_score.__doc__
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--fleet", help="folder with one bag per demonstrator, or a fleet.yaml manifest")
    src.add_argument(
        "--synthetic",
        choices=("general", "low"),
        help="a synthetic 6-demonstrator fleet with known expertise (Table 6 levels)",
    )
    p.add_argument("--samples", type=int, default=2000, help="samples per synthetic demonstrator")
    p.add_argument(
        "--oracle",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="answer the alignment queries from ground truth when the fleet has it",
    )
    p.add_argument("--out", help="folder for the model, scores and expertise (written atomically)")
    add_arguments(p, ScorerSettings, ("torch_threads",))
    add_accept_untrusted(p)
    add_fleet_arguments(p)
    add_stage1_arguments(p)
    add_arguments(p.add_argument_group("live view"), ViewerSettings)
    p.set_defaults(func=cmd_score)
    p = sub.add_parser("record", help="record a simulated fleet into bags", description=cmd_record.__doc__)
    p.add_argument("--policies", required=True, help="folder with optimal.safetensors and suboptimal.safetensors")
    p.add_argument("--env", help="gymnasium task id (default: the one the checkpoints were trained on)")
    p.add_argument(
        "--preset",
        choices=("general", "low"),
        default="general",
        help="Table 6 expertise levels: general [0.1-0.9] or low [0.05-0.15] (default %(default)s)",
    )
    p.add_argument("--demonstrators", type=int, default=6, help="how many (2, 4, 6, 8 in Table 6; default %(default)s)")
    p.add_argument("--alphas", help="explicit comma-separated expertise levels, instead of a preset")
    p.add_argument("--samples", type=int, default=5000, help="samples per demonstrator (default %(default)s)")
    p.add_argument(
        "--suboptimal",
        choices=SUBOPTIMAL,
        default="shared",
        help="one early checkpoint for all, or each operator suboptimal in its own way (calibrated by the "
        "policies folder's operators.json)",
    )
    p.add_argument(
        "--mixture",
        choices=MIXTURES,
        default="separate",
        help="whole episodes of π* or π_sub, pairs drawn at random from their rollouts (the paper's), "
        "switched per step, or lapses: a good/bad Markov chain per operator",
    )
    p.add_argument(
        "--lapse-length",
        type=float,
        default=LAPSE_LENGTH,
        help="--mixture lapses: mean length of a run of good steps (default %(default)s)",
    )
    p.add_argument(
        "--stochastic",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="sample actions from the policies' Gaussians instead of acting by their means (the default, as "
        "trained policies are usually run to demonstrate); much harder to score: see BENCHMARKS.md",
    )
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    from hetero_il_ros.bag_io.record import BAG_FORMATS

    p.add_argument(
        "--bag-format",
        choices=BAG_FORMATS,
        default="schema",
        help="our DemoSample messages, or what a robot records: JointState states, Float64MultiArray commands, "
        "episodes separated by a pause, truth in labels/<id>.npy (default %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="new folder for the fleet (refused if it holds anything)")
    p.set_defaults(func=cmd_record)
    p = sub.add_parser(
        "demo",
        help="run the node suite on the shipped default fleet and print the expertise table",
        description=cmd_demo.__doc__,
    )
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser(
        "benchmark",
        help="run a benchmark from bench/ (results belong in BENCHMARKS.md)",
        description=cmd_benchmark.__doc__,
    )
    p.add_argument("name", choices=BENCHMARKS, help="which benchmark")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="its own arguments (see: hetero-il benchmark NAME --help)")
    p.set_defaults(func=cmd_benchmark)
    from hetero_il_ros.cli_curation import add_curation_commands

    add_curation_commands(sub)
    from hetero_il_ros.pipeline import add_pipeline_command

    add_pipeline_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
