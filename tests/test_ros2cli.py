"""The suite as a ROS 2 user drives it: the real `ros2` command line in a shell that sourced
`.venv/bin/activate` (README set-up), and a colcon build of both packages run from its install/.

ros2cli is a test dependency: pure-Python wheels built from the ros2/ros2cli sources (jazzy), kept
beside the repository in ../shared/tools/ros2cli (ROS2CLI_WHEELS overrides), which
scripts/setup.sh installs into the venv. Without those wheels these tests are skipped; with them
and no `ros2` in the venv, they fail and say to run the set-up. Every `ros2` command that can
runs with --no-daemon, so no daemon outlives the tests.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from importlib.metadata import distribution
from pathlib import Path

import numpy as np
import pytest
import yaml
from ros_harness import isolate_ros
from test_nodes import ALPHAS, FAST, write_fleet

isolate_ros()

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)
ACTIVATE = VENV / "bin" / "activate"
WHEELS = REPO / os.environ.get("ROS2CLI_WHEELS", "../shared/tools/ros2cli")  # relative to the repository
NODES = {"ingest", "scorer", "oracle", "trainer", "alignment_console"}
SCORER = [f"{name}:={value}" for name, value in FAST.items()]  # the node tests' quick Stage 1
LATCHED = "--qos-durability transient_local --qos-reliability reliable"

if not (VENV / "bin" / "ros2").exists():
    if any(WHEELS.glob("*.whl")):
        raise RuntimeError(f"the ros2cli wheels are in {WHEELS} but not installed in {VENV}: run scripts/setup.sh")
    pytest.skip(f"no ros2cli: no wheels in {WHEELS} (a test dependency, see scripts/setup.sh)", allow_module_level=True)


def user_env() -> dict[str, str]:
    """This process's environment less what activate sets, so the tests see what activate does."""
    return {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "VIRTUAL_ENV")}


def shell(command: str, setup: tuple[Path, ...] = (), timeout: float = 120, cwd: Path | None = None):
    """`command` in bash after `source .venv/bin/activate` and then each of `setup`."""
    sources = " && ".join(f'source "{p}"' for p in (ACTIVATE, *setup))
    return subprocess.run(
        ["bash", "-c", f"{sources} && {command}"],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=user_env(),
        cwd=cwd,
    )


def ros2(command: str, setup: tuple[Path, ...] = (), timeout: float = 120) -> str:
    done = shell(f"ros2 {command}", setup, timeout)
    assert done.returncode == 0, f"ros2 {command}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done.stdout


def until(what: str, attempt, timeout: float = 120):
    """`attempt()` again until it returns something truthy (discovery and fits take their time)."""
    deadline = time.monotonic() + timeout
    while not (result := attempt()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.2)
    return result


class RosRun:
    """`ros2 run hetero_il_ros NODE --ros-args ...` in its own session, stopped as Ctrl-C stops it."""

    def __init__(self, node: str, params: list[str], log: Path, setup: tuple[Path, ...] = ()) -> None:
        sources = " && ".join(f'source "{p}"' for p in (ACTIVATE, *setup))
        args = " ".join(f"-p '{p}'" for p in params)
        self.log = log
        with open(log, "x") as fh:
            self.proc = subprocess.Popen(
                ["bash", "-c", f"{sources} && exec ros2 run hetero_il_ros {node} --ros-args {args}"],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=user_env(),
                start_new_session=True,
            )

    def stop(self) -> int:
        """SIGINT to the session (ros2 run and the node under it, as a terminal's Ctrl-C); the exit code."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            return self.proc.wait()


@pytest.fixture
def ros_run(tmp_path):
    started: list[RosRun] = []

    def start(node: str, params: list[str], setup: tuple[Path, ...] = ()) -> RosRun:
        run = RosRun(node, params, tmp_path / f"{node}.log", setup)
        started.append(run)
        return run

    yield start
    for run in started:
        code = run.stop()
        print(f"--- ros2 run {run.log.stem} (exit {code}) ---\n{run.log.read_text(errors='replace')[-3000:]}")


def echo_once(topic: str, msgtype: str, setup: tuple[Path, ...] = ()) -> dict:
    """The first message `ros2 topic echo --once` prints, parsed (its YAML ends with '---')."""
    out = ros2(f"topic echo --no-daemon --once {LATCHED} {topic} {msgtype}", setup, timeout=60)
    return yaml.safe_load(out.split("\n---")[0])


def console_scripts() -> set[str]:
    return {ep.name for ep in distribution("hetero_il_ros").entry_points if ep.group == "console_scripts"}


def test_activate_sets_the_ament_prefix_once_and_deactivate_restores_it():
    done = subprocess.run(
        [
            "bash",
            "-c",
            f'source "{ACTIVATE}"; source "{ACTIVATE}"; echo "$AMENT_PREFIX_PATH"; deactivate; '
            'echo "${AMENT_PREFIX_PATH-unset}"',
        ],
        capture_output=True,
        text=True,
        env={**user_env(), "AMENT_PREFIX_PATH": "/opt/ros/jazzy"},
    )
    assert done.stdout.splitlines() == [f"{VENV}:/opt/ros/jazzy", "/opt/ros/jazzy"], done.stderr
    alone = shell('echo "$AMENT_PREFIX_PATH"; deactivate; echo "${AMENT_PREFIX_PATH-unset}"')
    assert alone.stdout.splitlines() == [str(VENV), "unset"], alone.stderr


def test_ros2_pkg_and_interface_find_both_packages_in_the_venv():
    assert NODES < console_scripts()
    lines = ros2("pkg executables hetero_il_ros").split()
    assert set(zip(lines[::2], lines[1::2], strict=True)) == {("hetero_il_ros", e) for e in console_scripts()}
    assert ros2("pkg prefix hetero_il_ros").strip() == ros2("pkg prefix hetero_il_msgs").strip() == str(VENV)
    shown = ros2("interface show hetero_il_msgs/msg/FleetExpertise")
    defined = (REPO / "msg_schemas" / "hetero_il_msgs" / "msg" / "FleetExpertise.msg").read_text()
    assert defined.splitlines()[-1].strip() in shown


def alignment_answers(response: str, truth: dict[str, np.ndarray]) -> tuple[str, list[bool]]:
    """The query id of a `ros2 service call` GetAlignmentQuery response and, per sample, whether its
    predicted label is right by the fleet's ground truth."""
    query_id = re.search(r"query_id='(\w+)'", response).group(1)
    samples = re.findall(r"demonstrator_id='([^']+)', index=(\d+),.*?predicted_optimal=(True|False)", response)
    assert samples, response
    return query_id, [bool(truth[d][int(i)]) == (p == "True") for d, i, p in samples]


def test_ros2_run_scores_a_fleet_and_answers_through_the_command_line(tmp_path, ros_run):
    dataset, truth = write_fleet(tmp_path / "fleet")
    labels = {d.demonstrator_id: np.asarray(t, bool) for d, t in zip(dataset, truth.aligned(dataset), strict=True)}
    ingest = ros_run("ingest", [f"fleet:={tmp_path / 'fleet'}"])
    scorer = ros_run("scorer", [f"output_dir:={tmp_path / 'out'}", *SCORER])

    described = until(
        "ros2 param describe /scorer",
        lambda: (
            (out := shell("ros2 param describe --no-daemon /scorer restarts pool")).returncode == 0
            and "Parameter name: pool" in out.stdout
            and out.stdout
        ),
        timeout=60,
    )
    for name, kind in (("restarts", "integer"), ("pool", "string")):
        block = described.split(f"Parameter name: {name}\n")[1].split("Parameter name:")[0]
        assert f"Type: {kind}" in block and re.search(r"Description: \S", block), described
    assert "Additional constraints: one of sample | episode | markov" in described.split("Parameter name: pool")[1]
    # each --no-daemon call discovers the node afresh: "Node not found" until discovery completes
    get = "ros2 param get --no-daemon /scorer restarts"
    restarts = until(get, lambda: (out := shell(get)).returncode == 0 and out.stdout, timeout=60)
    assert f"Integer value is: {FAST['restarts']}" in restarts  # -p passed on by ros2 run

    query = "service call /scorer/alignment_query hetero_il_msgs/srv/GetAlignmentQuery '{n: 5}'"
    response = until("an alignment query", lambda: "ok=True" in (out := ros2(query)) and out, timeout=180)
    query_id, answers = alignment_answers(response, labels)
    assert len(answers) == 5 + 2 * 5  # and the scorer's 5 label checks of each label
    verdict = ros2(
        "service call /scorer/alignment_verdict hetero_il_msgs/srv/SubmitAlignmentVerdict "
        f"'{{query_id: {query_id}, label_correct: [{', '.join(str(a).lower() for a in answers)}]}}'"
    )
    assert "accepted=True" in verdict, verdict
    again = ros2(
        "service call /scorer/alignment_verdict hetero_il_msgs/srv/SubmitAlignmentVerdict "
        f"'{{query_id: {query_id}, label_correct: [{', '.join(['true'] * len(answers))}]}}'"
    )
    assert "accepted=False" in again and "already" in again, again

    expertise = echo_once("/scorer/expertise", "hetero_il_msgs/msg/FleetExpertise")
    assert expertise["alignment"] == ("flipped" if "flipped=True" in verdict else "verified")
    assert [d["demonstrator_id"] for d in expertise["demonstrators"]] == ["demo_0", "demo_1", "demo_2"]
    assert [d["num_samples"] for d in expertise["demonstrators"]] == [1000, 1000, 1000]
    alpha = np.array([d["alpha"] for d in expertise["demonstrators"]])
    assert np.abs(alpha - np.array(ALPHAS)).mean() < 0.03, alpha
    assert expertise["model_dir"] == str(tmp_path / "out" / "model")
    trust = json.loads((tmp_path / "out" / "trust.json").read_text())  # echo shortens long strings: count them
    assert expertise["trusted"] == trust["trusted"]
    assert (len(expertise["trust_reasons"]), len(expertise["trust_cautions"])) == (
        len(trust["reasons"]),
        len(trust["cautions"]),
    )
    assert scorer.stop() == 0 and ingest.stop() == 0  # Ctrl-C through ros2 run: both nodes stop cleanly


def repo_state() -> str:
    """Every path git sees in the repository, ignored ones included (a build must add none)."""
    return subprocess.run(
        ["git", "status", "--porcelain", "--ignored", "--untracked-files=all"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout


def test_colcon_builds_both_packages_and_ros2_run_works_from_its_install(tmp_path, ros_run):
    """colcon from the registry on the README's command line, built outside the repository."""
    before = repo_state()
    t0 = time.monotonic()
    build = shell(
        f"colcon --log-base {tmp_path / 'log'} build --base-paths {REPO} {REPO / 'msg_schemas'} "
        f"--build-base {tmp_path / 'build'} --install-base {tmp_path / 'install'}",
        timeout=600,
        cwd=tmp_path,
    )
    print(f"colcon build: {time.monotonic() - t0:.1f} s")
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    assert "Finished <<< hetero_il_msgs" in build.stdout and "Finished <<< hetero_il_ros" in build.stdout
    assert repo_state() == before  # nothing written into the source tree
    install = (tmp_path / "install" / "setup.bash",)
    assert ros2("pkg prefix hetero_il_ros", install).strip() == str(tmp_path / "install" / "hetero_il_ros")
    assert ros2("pkg prefix hetero_il_msgs", install).strip() == str(tmp_path / "install" / "hetero_il_msgs")
    lines = ros2("pkg executables hetero_il_ros", install).split()
    assert set(lines[1::2]) == console_scripts()
    imported = shell(
        "python -c 'import hetero_il_msgs.msg, hetero_il_ros; print(hetero_il_msgs.msg.__file__)'", install
    )
    assert imported.stdout.startswith(str(tmp_path / "install" / "hetero_il_msgs")), imported.stderr

    write_fleet(tmp_path / "fleet", samples=200)
    ingest = ros_run("ingest", [f"fleet:={tmp_path / 'fleet'}"], install)
    summary = until(
        "the finished ingest summary",  # ingest latches progress summaries before the final one
        lambda: (
            (s := echo_once("/fleet/ingest_summary", "hetero_il_msgs/msg/IngestSummary", install))["finished"] and s
        ),
    )
    assert {r["demonstrator_id"]: r["accepted"] for r in summary["reports"]} == {
        "demo_0": 200,
        "demo_1": 200,
        "demo_2": 200,
    }
    assert f"{tmp_path / 'install' / 'hetero_il_ros' / 'lib' / 'hetero_il_ros' / 'ingest'}" in ps_args(ingest)
    assert ingest.stop() == 0


def ps_args(run: RosRun) -> str:
    """The command lines of the processes in `run`'s session (ros2 run and the node it started)."""
    return subprocess.run(["ps", "-ww", "-o", "args=", "-s", str(run.proc.pid)], capture_output=True, text=True).stdout
