"""The trainer node in its own process, and `hetero-il pipeline` running the whole suite end to end.

The trainer test plays the scorer and ingest itself (a latched FleetExpertise naming a saved
model, the fleet's chunks on the replayed stream), so only the trainer's own behaviour is timed
there; the pipeline test runs every node, as the demo does, on a tiny recorded fleet.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from ros_harness import Client, isolate_ros

from hetero_il_ros.pipeline import NodeProcess

isolate_ros()

from hetero_il_msgs.msg import DemonstrationChunk, DemonstratorExpertise, FleetExpertise, TrainerProgress  # noqa: E402

from hetero_il_ros.app.contracts import DONE_PREFIX as DONE  # noqa: E402
from hetero_il_ros.app.contracts import EXIT_OK, EXIT_UNTRUSTED  # noqa: E402
from hetero_il_ros.app.contracts import FAILED_PREFIX as FAILED  # noqa: E402
from hetero_il_ros.app.training import POLICY, SOURCE  # noqa: E402
from hetero_il_ros.cli import main as hetero_il  # noqa: E402
from hetero_il_ros.cli_curation import load_learning_curves  # noqa: E402
from hetero_il_ros.core.dataset import FleetDataset  # noqa: E402
from hetero_il_ros.core.demonstrators import DemonstratorPolicy  # noqa: E402
from hetero_il_ros.core.em import Stage1Config, train_scoring_model  # noqa: E402
from hetero_il_ros.core.fleet_sim import mixture_demonstrator  # noqa: E402
from hetero_il_ros.core.samples import Samples  # noqa: E402
from hetero_il_ros.fleet_transport import make_chunks  # noqa: E402
from hetero_il_ros.nodes.common import LATCHED, REPLAYED_STREAM, chunk_to_msg  # noqa: E402

POLICIES = Path(__file__).resolve().parents[1] / "bags" / "policies" / "Hopper-v5"
ALPHAS = [0.2, 0.8]
# a few seconds per iteration: a short warm-up, a few hundred SAC steps, one evaluation episode
TINY = {"env_steps": 150, "learning_starts": 100, "f_steps": 20, "eval_episodes": 1}


@pytest.fixture(scope="module")
def hopper_fleet(tmp_path_factory):
    """Two Hopper demonstrators (α = 0.2, 0.8) of 300 real samples and a Stage 1 model saved as the scorer does."""
    optimal = DemonstratorPolicy.load(POLICIES / "optimal.safetensors")
    sub = DemonstratorPolicy.load(POLICIES / "suboptimal.safetensors")
    env, rng = gym.make("Hopper-v5"), np.random.default_rng(0)
    arrays = {}
    for i, alpha in enumerate(ALPHAS):
        traj = mixture_demonstrator(env, optimal, sub, alpha, 300, rng, seed=1000 * i)
        arrays[f"demo_{i}"] = (traj.states, traj.actions)
    dataset = FleetDataset.from_arrays(arrays)
    config = Stage1Config(hidden=(32, 32), lr=1e-3, batch_size=200, epochs=5)
    model = train_scoring_model(dataset, np.array(ALPHAS), config)
    model_dir = tmp_path_factory.mktemp("scorer") / "model"
    model.save(model_dir, {"demonstrators": dataset.ids, "alpha": ALPHAS, "alpha_prime": 0.5})
    return dataset, model_dir


class FakeUpstream:
    """What ingest and the scorer would publish, from the test's own client (kept for late joiners)."""

    def __init__(self, client: Client, dataset: FleetDataset, model_dir: Path):
        self.client, self.dataset, self.model_dir = client, dataset, model_dir
        self.expertise = client.node.create_publisher(FleetExpertise, "/scorer/expertise", LATCHED)
        self.chunks = client.node.create_publisher(DemonstrationChunk, "/fleet/demonstrations", REPLAYED_STREAM)

    def publish_expertise(self, run_id: str, trust_reasons: tuple[str, ...] = ()) -> None:
        self.expertise.publish(
            FleetExpertise(
                run_id=run_id,
                alignment="verified",
                model_dir=str(self.model_dir),
                model="paper",
                trusted=not trust_reasons,
                trust_reasons=list(trust_reasons),
                interval_level=0.9,
                demonstrators=[
                    DemonstratorExpertise(
                        demonstrator_id=d.demonstrator_id, alpha=a, num_samples=len(d), alpha_low=a, alpha_high=a
                    )
                    for d, a in zip(self.dataset, ALPHAS, strict=True)
                ],
            )
        )

    def publish_fleet(self) -> None:
        for d in self.dataset:
            n = len(d)
            record = Samples.of(d.states, d.actions, np.zeros(n), np.arange(n))
            for c in make_chunks("test", d.demonstrator_id, "", record, 128):
                self.chunks.publish(chunk_to_msg(c))


class Progress:
    def __init__(self, client: Client, trainer: str = "trainer"):
        self.msgs: list[TrainerProgress] = []
        topic = f"/{trainer}/progress"  # private to the trainer node: it moves with a new node name
        client.node.create_subscription(TrainerProgress, topic, self.msgs.append, REPLAYED_STREAM)

    def iterations(self) -> list[int]:
        for m in self.msgs:
            assert not m.message.startswith(FAILED), m.message
        return [m.iteration for m in self.msgs]


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def wait_for_log(client: Client, proc: NodeProcess, text: str) -> None:
    client.spin_until(lambda: text in proc.output(), what=f"{text!r} in {proc.log.name}")


UNTRUSTED_REASON = "the interval of 'demonstrator_0' is 0.05-0.50: too wide to act on"


def test_trainer_takes_the_last_model_reports_and_resumes_after_a_kill(hopper_fleet, tmp_path, client):
    dataset, model_dir = hopper_fleet
    upstream, progress = FakeUpstream(client, dataset, model_dir), Progress(client)
    params = {**TINY, "checkpoint_dir": tmp_path / "ckpt", "iterations": 3}
    first = NodeProcess("trainer", params, tmp_path)
    try:
        upstream.publish_expertise("a-r1")
        wait_for_log(client, first, "model of expertise a-r1")
        upstream.publish_expertise("b-r2", (UNTRUSTED_REASON,))  # before training started: replaces the model
        wait_for_log(client, first, "model of expertise b-r2 (alignment verified), replacing a-r1")
        wait_for_log(client, first, f"the Stage 1 result b-r2 it learns from is UNTRUSTED ({UNTRUSTED_REASON})")
        upstream.publish_fleet()
        client.spin_until(lambda: progress.iterations(), what="the first iteration's progress")
        one = progress.msgs[0]
        assert one.iteration == 1 and one.env_steps == TINY["learning_starts"] + TINY["env_steps"]
        assert math.isfinite(one.eval_return) and 0 <= one.surrogate_reward <= 13.82  # log f - log 1e-6
        assert one.dopt_size == 300  # ⌊mean(α̂)·|D|⌋
        assert one.message.startswith("iteration 1/3: return")
        source = json.loads((tmp_path / "ckpt" / SOURCE).read_text())
        assert (source["run_id"], source["trusted"], source["trust_reasons"]) == ("b-r2", False, [UNTRUSTED_REASON])
        upstream.publish_expertise("c-r3")  # after training started: only reported
        wait_for_log(client, first, "expertise c-r3 (alignment verified) arrived after training started from b-r2")
    finally:
        first.stop(signal.SIGKILL)
    done = int((tmp_path / "ckpt" / "latest").read_text().strip().removeprefix("iter_"))
    assert done >= 1
    progress = Progress(client, "trainer_again")
    second = NodeProcess("trainer", {**params, "iterations": done + 1}, tmp_path, node_name="trainer_again")
    try:
        client.spin_until(lambda: progress.iterations(), what="progress after the restart")
        assert progress.iterations() == [done + 1]  # continues from the checkpoint, not from 1
        assert progress.msgs[0].message.startswith(f"{DONE}iteration {done + 1}/{done + 1}")
        assert f"b-r2 it learns from is UNTRUSTED ({UNTRUSTED_REASON})" in progress.msgs[0].message
        log = second.output()
        assert f"resuming {tmp_path / 'ckpt'} after iteration {done}" in log
        assert "started from expertise b-r2, the scorer now publishes c-r3" in log
        policy = DemonstratorPolicy.load(tmp_path / "ckpt" / POLICY)
        assert policy.metadata["stage2_iteration"] == done + 1 and policy.metadata["stage1"] == source
    finally:
        assert second.stop() == 0  # SIGTERM: clean exit


def test_a_stop_mid_iteration_exits_cleanly_and_says_a_restart_resumes(hopper_fleet, tmp_path, client):
    dataset, model_dir = hopper_fleet
    upstream = FakeUpstream(client, dataset, model_dir)
    params = {"checkpoint_dir": tmp_path / "ckpt", "iterations": 2, **TINY, "env_steps": 100_000}  # hours of SAC
    trainer = NodeProcess("trainer", params, tmp_path)
    try:
        upstream.publish_expertise("a-r1")
        upstream.publish_fleet()
        wait_for_log(client, trainer, "iteration 1/2 under way")  # inside it, which a stop cannot interrupt
    finally:
        t0 = time.monotonic()
        code = trainer.stop()  # SIGTERM
    assert code == 0 and time.monotonic() - t0 < 10.0
    log = trainer.output()
    assert "stopped mid-iteration: a restart resumes from the last checkpoint" in log
    assert "terminate called" not in log and "Traceback" not in log
    assert not (tmp_path / "ckpt" / "latest").exists()  # no iteration finished: nothing claims to be one


def pipeline(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "hetero_il_ros.cli", "pipeline", *args, "--timeout", str(timeout)]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout + 30)


@pytest.fixture(scope="module")
def recorded_fleet(tmp_path_factory) -> Path:
    fleet = tmp_path_factory.mktemp("recorded") / "fleet"
    # 1500 samples: with 600, the optimal share of the 0.2 operator is the first 120 steps of one
    # π* episode, which look like every π_sub episode's start (measured error 0.16 there)
    record = ["record", "--policies", str(POLICIES), "--alphas", "0.2,0.5,0.8", "--samples", "1500"]
    record += ["--out", str(fleet)]
    assert hetero_il(record) == 0
    return fleet


STAGE1 = ["--restarts", "2", "--epochs", "15", "--lr", "1e-3", "--batch-size", "300"]
STAGE2 = ["--trainer-iterations", "1", "--env-steps", "150", "--learning-starts", "100", "--eval-episodes", "1"]


def test_pipeline_runs_every_node_and_reports_expertise_and_training(recorded_fleet, tmp_path):
    run = pipeline("--fleet", str(recorded_fleet), "--out", str(tmp_path / "run"), *STAGE1, *STAGE2)
    verdict = re.search(r"^(TRUSTED|UNTRUSTED: .+)$", run.stdout, re.MULTILINE)  # the topic's verdict, printed
    assert verdict is not None, run.stdout
    assert run.returncode == (EXIT_OK if verdict[1] == "TRUSTED" else EXIT_UNTRUSTED), run.stderr
    for node in ("ingest", "trainer", "oracle", "scorer"):
        assert f"started {node} (pid" in run.stderr
    assert "alignment by oracle" in run.stderr and "ingest: 3 demonstrators, 4500 samples" in run.stderr
    assert re.search(r"expertise \S+-r1 \(alignment (verified|flipped),", run.stdout)  # the oracle settled it
    rows = [line.split() for line in run.stdout.splitlines() if line.startswith("demonstrator_")]
    assert [r[0] for r in rows] == ["demonstrator_0", "demonstrator_1", "demonstrator_2"]
    assert all(abs(float(alpha) - float(true)) < 0.15 for _, _, alpha, true, *_ in rows)  # against the labels
    assert "trainer: iteration 1, 250 env steps, true return" in run.stdout
    curves = load_learning_curves(tmp_path / "run" / "trainer" / "learning_curves.json")  # as report reads them
    assert {k: [i for i, _ in v] for k, v in curves.items()} == {
        "true return": [1],
        "surrogate reward": [1],
        "D_opt size": [1],
    }
    assert re.search(rf"true return {curves['true return'][0][1]:.1f}, surrogate reward", run.stdout)
    assert DemonstratorPolicy.load(tmp_path / "run" / "trainer" / POLICY).metadata["stage2_iteration"] == 1
    assert "not a clean stop" not in run.stderr  # every node exited 0 on SIGTERM


@pytest.mark.parametrize(
    ("option", "said"),
    [
        (("--method", "gail_os_oracle"), "--method: method must be one of"),  # oracle methods need ground truth
        (("--env", "Hoper-v5"), "--env: env_id 'Hoper-v5' is not a registered gymnasium task"),
        (("--env-steps", "0"), "--env-steps: env_steps must be >= 1, got 0"),
    ],
)
def test_pipeline_refuses_a_bad_trainer_setting_before_any_node_starts(recorded_fleet, tmp_path, option, said):
    before = {p: p.read_bytes() for p in recorded_fleet.rglob("*") if p.is_file()}
    run = pipeline("--fleet", str(recorded_fleet), "--out", str(tmp_path / "run"), *option)
    assert run.returncode == 2, run.stderr  # EXIT_USAGE: at once, not when the trainer meets it after Stage 1
    assert said in run.stderr
    assert "started" not in run.stderr and not (tmp_path / "run").exists()
    assert {p: p.read_bytes() for p in recorded_fleet.rglob("*") if p.is_file()} == before


def test_pipeline_stops_everything_and_says_why_when_a_node_dies(recorded_fleet, tmp_path):
    """A node killed from outside (as the OOM killer would) leaves no log line of its own: the pipeline
    must notice the exit, say which node and how it ended, and stop and reap every other node."""
    command = [sys.executable, "-m", "hetero_il_ros.cli", "pipeline", "--fleet", str(recorded_fleet)]
    command += ["--out", str(tmp_path / "run"), *STAGE1, *STAGE2, "--timeout", "240"]
    with open(tmp_path / "stdout", "w") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=subprocess.PIPE, text=True)
        said, pids = [], []
        for line in proc.stderr:
            said.append(line)
            if started := re.search(r"started (\w+) \(pid (\d+)", line):
                pids.append(int(started[2]))
                if started[1] == "trainer":
                    os.kill(pids[-1], signal.SIGKILL)
        assert proc.wait(60) == 1
    stderr = "".join(said)
    assert "hetero-il pipeline: trainer was killed by SIGKILL" in stderr
    assert len(pids) >= 3  # ingest, trainer, oracle (and the scorer if ingest finished before the kill was seen)
    for pid in pids:  # each one stopped and reaped
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
