"""`hetero-il pipeline`: the node suite on one fleet, every node its own process, watched to the end.

ingest publishes the fleet; once it has finished, the scorer starts and waits for exactly the
demonstrators ingest accepted (the stream is replayed to it); the oracle answers the alignment
query from the fleet's labels (a simulated fleet); the trainer runs Stage 2 on the scorer's model.
Each is `python -m hetero_il_ros.nodes.<name> --ros-args -p ...` with localhost-only discovery on a
ROS domain of the run's own (both unless already set), logging to OUT/logs/<node>.log (<node>.2.log
and on when an earlier run's log is there). The nodes die with the pipeline, kill -9 included
(PR_SET_PDEATHSIG), and OUT takes one pipeline at a time (a lock file names the holder). Progress
goes to stderr; the expertise table (against the truth when the fleet has labels) and the
trainer's last report to stdout. Every node is stopped with SIGTERM at the end. ROS and torch are
imported only when the command runs: every `hetero-il` command builds this module's parser.
Exit codes: 0 done, 1 a node failed, exited early, or the run timed out (the reason is printed),
2 bad arguments or fleet, 3 done but the Stage 1 result is untrusted (as `score`; --accept-untrusted
makes it 0), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from hetero_il_ros.app.contracts import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_UNTRUSTED,
    EXIT_USAGE,
    INGEST_SUMMARY,
    SCORER_EXPERTISE,
    SCORER_STATUS,
    TRAINER_PROGRESS,
    ScorerPhase,
    TrainerPhase,
)
from hetero_il_ros.app.output_folder import OutputFolderError, refuse_out_in_fleet, take_output_folder
from hetero_il_ros.app.settings import (
    ScorerSettings,
    Stage1Settings,
    add_accept_untrusted,
    add_arguments,
    add_stage1_arguments,
    as_parameters,
    from_args,
    options_given,
)
from hetero_il_ros.bag_io.fleet_options import given_in_args
from hetero_il_ros.progress import stage1_unit
from hetero_il_ros.supervision import PARENT_ENV

LEARNING_CURVES = "learning_curves.json"  # in OUT/trainer
# The trainer settings the pipeline offers, and its defaults for a run that ends in minutes
STAGE2_OPTIONS = ("env_id", "method", "iterations", "env_steps", "learning_starts", "eval_episodes")
SHORT_STAGE2 = {"env_id": None, "iterations": 2, "env_steps": 1000, "learning_starts": 1000, "eval_episodes": 3}


class PipelineError(RuntimeError):
    """A node failed or the run cannot go on; the message says which and why."""


def ros_param(value) -> str:
    """A value as `-p name:=value` wants it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(ros_param(v) for v in value) + "]"
    return str(value)


class NodeProcess:
    """One node of the suite in its own process, its output in a log file (the pipeline's and the tests')."""

    def __init__(
        self,
        name: str,
        params: dict,
        log_dir: Path,
        node_name: str | None = None,
        namespace: str | None = None,
        params_file: Path | None = None,
    ) -> None:
        self.name = node_name or name
        self.log = new_log(log_dir, f"{namespace.strip('/').replace('/', '.')}.{self.name}" if namespace else self.name)
        args = [sys.executable, "-m", f"hetero_il_ros.nodes.{name}", "--ros-args"]
        if params_file is not None:
            args += ["--params-file", str(params_file)]
        for key, value in params.items():
            args += ["-p", f"{key}:={ros_param(value)}"]
        if node_name:
            args += ["-r", f"__node:={node_name}"]
        if namespace:
            args += ["-r", f"__ns:={namespace}"]
        env = {**os.environ, PARENT_ENV: str(os.getpid())}  # the node dies with this process (nodes/common.py)
        with open(self.log, "x") as fh:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def tail(self, lines: int = 15) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

    def terminate(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """`terminate` with `sig`, then `wait`: the exit code."""
        self.terminate(sig)
        return self.wait(timeout)

    def wait(self, timeout: float = 20.0) -> int:
        """The exit code; SIGKILL if it has not exited within `timeout` (of a SIGTERM).

        Before the kill, SIGUSR1 makes the node write every thread's stack to its log, so the
        place where it hung is on record."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGUSR1)
            try:
                return self.proc.wait(2.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                return self.proc.wait()


def exit_status(code: int) -> str:
    """How a node's process ended, in words: a negative code is the signal that killed it (the OOM
    killer's SIGKILL, say), which no log of the node's own can record."""
    if code >= 0:
        return f"exited with code {code}"
    try:
        return f"was killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"was killed by signal {-code}"


def new_log(log_dir: Path, name: str) -> Path:
    """`name.log`, or `name.2.log`, `name.3.log`, ... when an earlier run's log is there: a crashed
    run's log is evidence, never written over."""
    log, n = log_dir / f"{name}.log", 1
    while log.exists():
        n += 1
        log = log_dir / f"{name}.{n}.log"
    return log


def isolate_ros() -> str:
    """Localhost-only discovery and a domain of this run's own, unless the caller chose them; the domain."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    return os.environ["ROS_DOMAIN_ID"]


def fleet_env_id(fleet: Path) -> str | None:
    """The task a recorded fleet names in its manifest (`hetero-il record` writes it), if any."""
    manifest = fleet if fleet.is_file() else fleet / "fleet.yaml"
    if not manifest.is_file():
        return None
    doc = yaml.safe_load(manifest.read_text()) or {}
    return (doc.get("recording") or {}).get("env_id")


class Console:
    """Progress lines on stderr, stamped with the time since the start."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def __call__(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t0:7.1f} s] {text}", file=sys.stderr, flush=True)


class Pipeline:
    """Starts the nodes, watches their topics and processes, and stops them all."""

    def __init__(
        self, args: argparse.Namespace, params: dict, out: Path, truth: dict[str, float] | None, say: Console
    ) -> None:
        import rclpy
        from hetero_il_msgs.msg import FleetExpertise, IngestSummary, ScorerStatus, TrainerProgress
        from rclpy.signals import SignalHandlerOptions

        from hetero_il_ros.nodes.common import LATCHED, LATCHED_FROM_MANY, REPLAYED_STREAM, STATUS

        self.args, self.params, self.out, self.truth = args, params, out, truth
        self.say = say
        self.nodes: list[NodeProcess] = []
        self.summary = self.status = self.expertise = None
        self.progress: list[TrainerProgress] = []
        self._last_status = 0.0
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)  # signals are ours
        self.node = rclpy.create_node("pipeline_monitor", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        sub = self.node.create_subscription
        sub(IngestSummary, INGEST_SUMMARY.used, self._on_summary, LATCHED_FROM_MANY)
        sub(ScorerStatus, SCORER_STATUS.used, self._on_status, STATUS)
        sub(FleetExpertise, SCORER_EXPERTISE.used, self._on_expertise, LATCHED)
        sub(TrainerProgress, TRAINER_PROGRESS.used, self._on_progress, REPLAYED_STREAM)

    def start(self, name: str, params: dict) -> None:
        self.nodes.append(NodeProcess(name, params, self.out / "logs"))
        self.say(f"started {name} (pid {self.nodes[-1].proc.pid}, log {self.nodes[-1].log})")

    # -- what the nodes report ------------------------------------------------------------------
    def _on_summary(self, msg) -> None:
        self.summary = msg

    def _on_status(self, msg) -> None:
        changed = self.status is None or msg.phase != self.status.phase
        self.status = msg
        if changed or (msg.phase == ScorerPhase.TRAINING and time.monotonic() - self._last_status > 5.0):
            self._last_status = time.monotonic()
            detail = msg.message
            if msg.phase == ScorerPhase.TRAINING and msg.epoch:
                shown = stage1_unit(msg.model, msg.restart, msg.restarts_total, msg.dispersion)
                shown["epoch"] = f"{msg.epoch}/{msg.epochs_total}"
                if math.isfinite(msg.eta_s):
                    shown["ETA"] = f"{msg.eta_s:.0f} s"
                detail = ", ".join(f"{k} {v}" for k, v in shown.items())
            self.say(f"scorer: {msg.phase}" + (f" - {detail}" if detail else ""))

    def _on_expertise(self, msg) -> None:
        if self.expertise is None or msg.run_id != self.expertise.run_id:
            self.say(f"scorer: expertise {msg.run_id} published, alignment {msg.alignment}")
        self.expertise = msg

    def _on_progress(self, msg) -> None:
        self.progress.append(msg)
        self.say(f"trainer: {msg.message}")

    # -- waiting --------------------------------------------------------------------------------
    def wait(self, condition, what: str, deadline: float) -> None:
        """Spin until `condition()`; raise PipelineError if a node exits, fails, or time runs out."""
        while not condition():
            for n in self.nodes:
                if n.proc.poll() is not None:
                    raise PipelineError(f"{n.name} {exit_status(n.proc.returncode)}; its log ends:\n{n.tail()}")
            if self.status is not None and self.status.phase == ScorerPhase.FAILED:
                raise PipelineError(f"the scorer failed: {self.status.message}")
            if self.progress and self.progress[-1].phase == TrainerPhase.FAILED:
                raise PipelineError(f"the trainer {self.progress[-1].message}")
            if time.monotonic() > deadline:
                raise PipelineError(f"timed out after {self.args.timeout:.0f} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.1)

    def stop(self) -> list[str]:
        """SIGTERM every running node at once, then wait for each; those that did not exit cleanly.

        A node that exited before has been reported by `wait` already. One killed by the SIGTERM
        itself (-15) had not yet installed its handler (nodes/common.run): it was still importing, with
        nothing to lose."""
        running = [n for n in self.nodes if n.proc.poll() is None]
        for n in running:
            n.terminate()
        bad = []
        for n in running:
            code = n.wait()
            if code == -signal.SIGTERM:
                self.say(f"{n.name} was stopped while still starting up")
            elif code != 0:
                bad.append(f"{n.name} {exit_status(code)} (log {n.log}); its last lines:\n{n.tail(40)}")
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
        return bad

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> None:
        a = self.args
        deadline = time.monotonic() + a.timeout
        fleet_params = given_in_args(a)  # the user's fleet flags, passed on as the nodes' parameters
        self.start("ingest", {"fleet": a.fleet, **fleet_params})
        self.start("trainer", {**self.params["trainer"], "checkpoint_dir": str(self.out / "trainer")})
        if a.alignment == "oracle":
            self.start("oracle", {"fleet": a.fleet, **fleet_params})
        self.wait(lambda: self.summary is not None and self.summary.finished, "ingest to finish", deadline)
        accepted = [r.demonstrator_id for r in self.summary.reports if r.accepted]
        for r in self.summary.reports:
            if r.status != "ok":
                self.say(f"ingest: {r.demonstrator_id} {r.status}: {'; '.join(r.reasons)}")
        if len(accepted) < 2:
            raise PipelineError(f"ingest accepted {len(accepted)} demonstrators ({accepted}); Stage 1 needs 2 or more")
        self.say(f"ingest: {len(accepted)} demonstrators, {sum(r.accepted for r in self.summary.reports)} samples")
        scorer = {
            "output_dir": str(self.out / "scorer"),
            "expected_demonstrators": len(accepted),
            "wait_for_verdict": a.alignment != "none",
            "verdict_timeout_s": a.verdict_timeout_s,
            "torch_threads": a.torch_threads,
        }
        self.start("scorer", {**scorer, **self.params["scorer"]})
        if a.alignment == "human":
            self.say(
                f"answer the alignment query from another terminal: ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
                f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']} alignment_console"
            )
        self.wait(lambda: self.expertise is not None, "the scorer's expertise", deadline)
        self.print_expertise()
        self.wait(lambda: self.progress and self.progress[-1].phase == TrainerPhase.DONE, "the trainer", deadline)

    def print_expertise(self) -> None:
        from hetero_il_ros.tables import expertise_table, verdict_line

        e = self.expertise
        ids = [d.demonstrator_id for d in e.demonstrators]
        truth = [self.truth.get(i, math.nan) for i in ids] if self.truth is not None else None
        interval = ([d.alpha_low for d in e.demonstrators], [d.alpha_high for d in e.demonstrators], e.interval_level)
        print(f"expertise {e.run_id} (alignment {e.alignment}, model {e.model_dir}):")
        print(
            expertise_table(
                ids, [d.alpha for d in e.demonstrators], [d.num_samples for d in e.demonstrators], truth, interval
            )
        )
        print(verdict_line(e.trusted, e.trust_reasons, e.trust_cautions))
        sys.stdout.flush()

    def iteration_reports(self) -> list:
        """The trainer's progress reports of iterations (not of a failure)."""
        return [p for p in self.progress if p.phase != TrainerPhase.FAILED]

    def print_trainer(self) -> None:
        """The last iteration's report (a failure has been printed as the reason already)."""
        reports = self.iteration_reports()
        if not reports:
            return
        p = reports[-1]
        print(
            f"trainer: iteration {p.iteration}, {p.env_steps} env steps, true return {p.eval_return:.1f}, "
            f"surrogate reward {p.surrogate_reward:.3f}, D_opt {p.dopt_size} ({p.dopt_changes} changed, "
            f"stable {p.stable_iterations}, frozen {p.dopt_frozen})\n  {p.message}"
        )

    def save_learning_curves(self) -> Path | None:
        """The trainer's progress as `hetero-il report --learning-curves` reads it: {name: [[iteration, value]]}."""
        from hetero_il_ros.core.atomic import atomic_write_text

        reports = self.iteration_reports()
        if not reports:
            return None
        fields = {"true return": "eval_return", "surrogate reward": "surrogate_reward", "D_opt size": "dopt_size"}
        curves = {
            name: [[p.iteration, float(getattr(p, f))] for p in reports if math.isfinite(getattr(p, f))]
            for name, f in fields.items()
        }
        return atomic_write_text(self.out / "trainer" / LEARNING_CURVES, json.dumps(curves, indent=2))


def _truth(args: argparse.Namespace) -> tuple[dict[str, float] | None, dict]:
    """Realised expertise per demonstrator from the fleet's labels (None for a fleet without them),
    and the fleet as read, with its skipped bags (for OUT/scorer/fleet.json)."""
    from hetero_il_ros.app.fleet_read import read_fleet_for

    dataset, read, truth = read_fleet_for(args.fleet, args)
    realised = None if truth is None else dict(zip(dataset.ids, truth.realised_alphas(dataset).tolist(), strict=True))
    return realised, read.description()


def node_parameters(args: argparse.Namespace) -> dict[str, dict]:
    """The scorer's Stage 1 parameters and the trainer's the options give, checked here as the nodes
    check them, so a bad one is refused before any node starts rather than when the trainer, waiting
    for Stage 1, meets it. The trainer gets only the options given: its node keeps its own defaults."""
    from hetero_il_ros.app.training import TrainerSettings

    stage1 = from_args(Stage1Settings, args)
    stage1.config()  # the checks between settings (core/stage1_config.py)
    from_args(TrainerSettings, args).config()
    return {"scorer": as_parameters(stage1), "trainer": options_given(TrainerSettings, args)}


def _interrupt(signum: int, frame) -> None:
    raise KeyboardInterrupt


def cmd_pipeline(args: argparse.Namespace) -> int:
    """Run ingest, scorer, oracle and trainer as separate processes on a fleet and report what they found."""
    from hetero_il_ros.bag_io.reader import BagReadError
    from hetero_il_ros.core.errors import FleetError

    say = Console()
    try:
        fleet = Path(args.fleet)
        args.env_id = args.env_id or fleet_env_id(fleet)
        if not args.env_id:
            raise ValueError(f"{fleet} does not name its task (no recording.env_id in fleet.yaml): pass --env")
        refuse_out_in_fleet(args)  # before the fleet is read: a refused --out costs no read
        out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hetero-il-pipeline-"))
        truth, description = _truth(args)
        params = node_parameters(args)
    except (FileNotFoundError, ValueError, FleetError, BagReadError, yaml.YAMLError) as err:
        print(f"hetero-il pipeline: {err}", file=sys.stderr)
        return EXIT_USAGE
    if args.alignment is None:
        args.alignment = "oracle" if truth is not None else "none"
    if args.alignment == "oracle" and truth is None:
        print(
            f"hetero-il pipeline: {args.fleet} has no labels for the oracle: use --alignment human|none",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        lock = take_output_folder(out, "hetero-il pipeline", "--out")  # the fleet refused it already
    except OutputFolderError as err:
        print(f"hetero-il pipeline: {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return _run_pipeline(args, params, out, truth, description, say)
    finally:
        lock.release()


def _run_pipeline(
    args: argparse.Namespace, params: dict, out: Path, truth: dict[str, float] | None, description: dict, say: Console
) -> int:
    """The run itself, on an output folder this process holds."""
    from hetero_il_ros.core.atomic import atomic_write_text
    from hetero_il_ros.run_output import FLEET_JSON

    (out / "logs").mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "scorer" / FLEET_JSON, json.dumps(description, indent=2))
    domain = isolate_ros()
    say(f"fleet {args.fleet}, task {args.env_id}, output {out}, ROS_DOMAIN_ID {domain}, alignment by {args.alignment}")
    # SIGTERM must unwind like Ctrl-C, or the nodes would outlive the pipeline
    signal.signal(signal.SIGTERM, _interrupt)
    pipeline = Pipeline(args, params, out, truth, say)
    code, reason = EXIT_OK, ""
    try:
        pipeline.run()
    except PipelineError as err:
        code, reason = EXIT_FAILED, str(err)
        say(f"{reason}; stopping the nodes")  # at once: stopping them can take seconds
    except KeyboardInterrupt:
        code, reason = EXIT_INTERRUPTED, "interrupted"
    finally:
        bad = pipeline.stop()
    pipeline.print_trainer()
    curves = pipeline.save_learning_curves()
    if curves is not None:
        say(f"learning curves in {curves} (hetero-il report --learning-curves)")
    for line in bad:
        say(f"not a clean stop: {line}")
    if reason:
        print(f"hetero-il pipeline: {reason}", file=sys.stderr)
        return code
    if bad:
        print("hetero-il pipeline: a node did not stop cleanly (see above)", file=sys.stderr)
        return EXIT_FAILED
    say(f"done: scorer output {out / 'scorer'}, policy {out / 'trainer' / 'policy.safetensors'}, logs {out / 'logs'}")
    if pipeline.expertise.trusted or args.accept_untrusted:
        return EXIT_OK
    say(f"the Stage 1 result is UNTRUSTED (reasons above): exit {EXIT_UNTRUSTED}; --accept-untrusted makes it 0")
    return EXIT_UNTRUSTED


def add_pipeline_command(sub: argparse._SubParsersAction) -> None:
    """`hetero-il pipeline`, registered on hetero-il's subparsers."""
    from hetero_il_ros.app.training import TrainerSettings
    from hetero_il_ros.bag_io.fleet_options import add_fleet_arguments

    p = sub.add_parser(
        "pipeline",
        help="run the node suite (ingest, scorer, oracle, trainer) on a fleet, each node a process",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--fleet", required=True, help="folder with one bag per demonstrator, or a fleet.yaml manifest")
    p.add_argument(
        "--out",
        help="folder for logs, scorer output and trainer checkpoints (default: a new temp dir); "
        "a trainer checkpoint already there is resumed",
    )
    p.add_argument(
        "--alignment",
        choices=("oracle", "human", "none"),
        help="who answers the alignment query: the fleet's labels (default when it has them), a person "
        "at alignment_console, or nobody (default otherwise)",
    )
    p.add_argument(
        "--timeout", type=float, default=3600.0, help="longest the whole run may take, s (default %(default)s)"
    )
    add_arguments(p, ScorerSettings, ("verdict_timeout_s", "torch_threads"), {"verdict_timeout_s": 600.0})
    add_accept_untrusted(p)
    add_fleet_arguments(p)
    add_stage1_arguments(p)
    g = p.add_argument_group("Stage 2 (the trainer node; by default a short run, env_id from the fleet's manifest)")
    add_arguments(g, TrainerSettings, STAGE2_OPTIONS, SHORT_STAGE2)
    p.set_defaults(func=cmd_pipeline)
