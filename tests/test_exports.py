"""Curated data in robot learners' formats, each reloaded by its own library: LeRobot and Minari.

The LeRobot test runs lerobot in its own environment (hetero_il_ros/lerobot_export.py says why):
made here by scripts/setup_lerobot.sh when missing (minutes, once per checkout); skipped only when
the package registry cannot be reached to make it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_curation import write_fleet

from hetero_il_ros.bag_io.reader import read_demo_bag
from hetero_il_ros.cli import main
from hetero_il_ros.lerobot_export import LEROBOT_DIR, SIDECAR, lerobot_python

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "bags" / "policies" / "Hopper-v5"
UNTRUSTED = ["--accept-untrusted"]  # tiny fits: the exports, not the verdict, are under test here


@pytest.fixture(scope="module")
def lerobot_env() -> Path:
    python = lerobot_python()
    if python.is_file():
        return python
    setup = subprocess.run(["bash", str(ROOT / "scripts" / "setup_lerobot.sh")], capture_output=True, text=True)
    if setup.returncode != 0:
        probe = subprocess.run(
            [sys.executable, "-m", "pip", "index", "versions", "lerobot"], capture_output=True, text=True, timeout=120
        )
        if probe.returncode != 0:
            pytest.skip(f"the package registry is unreachable, so lerobot's environment cannot be made: {probe.stderr}")
        pytest.fail(f"scripts/setup_lerobot.sh failed:\n{setup.stdout}\n{setup.stderr}")
    return python


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("exports")
    fleet = write_fleet(root / "fleet")
    args = ["score", "--fleet", str(fleet), "--restarts", "1", "--epochs", "10", "--lr", "1e-3", "--batch-size", "300"]
    assert main([*args, "--out", str(root / "run"), *UNTRUSTED]) == 0
    return fleet, root / "run"


RELOAD = """
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("hetero_il/lerobot_out", root=sys.argv[1])
keys = ["observation.state", "action", "score", "weight", "operator_alpha", "operator_index", "episode_index",
        "frame_index", "index"]
frames = [ds[i] for i in range(len(ds))]
print(json.dumps({"fps": ds.fps, "episodes": ds.num_episodes, "frames": len(ds),
                  "columns": {k: [f[k].tolist() for f in frames] for k in keys}}))
"""


def test_lerobot_export_reloads_frame_for_frame_with_lerobots_dataset(small_run, tmp_path, lerobot_env, monkeypatch):
    fleet, run = small_run
    monkeypatch.setenv("HETERO_IL_LEROBOT_PYTHON", str(lerobot_env))
    out = tmp_path / "lerobot_out"
    argv = ["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--top-k", "0.5"]
    assert main([*argv, "--format", "lerobot", "--weights", "alpha"]) == 0
    reload = subprocess.run(
        [str(lerobot_env), "-c", RELOAD, str(out / LEROBOT_DIR)], capture_output=True, text=True, timeout=300
    )
    assert reload.returncode == 0, reload.stderr
    got = json.loads(reload.stdout)
    cols = {k: np.array(v) for k, v in got["columns"].items()}
    sidecar = json.loads((out / LEROBOT_DIR / SIDECAR).read_text())
    expertise = json.loads((run / "expertise.json").read_text())["alpha"]
    trust = json.loads((run / "trust.json").read_text())
    assert got["fps"] == 125  # the bags' stamps are 8 ms apart
    assert (
        got["episodes"] == len(sidecar["episodes"]) and got["frames"] == json.load(open(out / "manifest.json"))["kept"]
    )
    np.testing.assert_array_equal(cols["index"], np.arange(got["frames"]))
    for ep in sidecar["episodes"]:
        rows = np.flatnonzero(cols["episode_index"] == ep["episode_index"])
        demo = ep["operator"]
        source = read_demo_bag(fleet / demo)
        src = np.flatnonzero((source.episodes == ep["source_episode"]) & (source.steps >= ep["first_step"]))[
            : len(rows)
        ]
        np.testing.assert_array_equal(cols["frame_index"][rows], np.arange(len(rows)))
        np.testing.assert_array_equal(source.steps[src], ep["first_step"] + np.arange(len(rows)))  # consecutive
        np.testing.assert_array_equal(cols["observation.state"][rows], source.states[src])  # every frame, exactly
        np.testing.assert_array_equal(cols["action"][rows], source.actions[src])
        assert sidecar["operators"][int(cols["operator_index"][rows[0]])] == demo
        np.testing.assert_allclose(cols["weight"][rows], expertise[demo], rtol=1e-6)  # --weights alpha
        np.testing.assert_allclose(cols["operator_alpha"][rows], expertise[demo], rtol=1e-6)
        assert ep["alpha_interval"] == trust["intervals"][demo] and ep["frames"] == len(rows)
        assert ep["mean_score"] == pytest.approx(float(cols["score"][rows].mean()), rel=1e-5)
    assert sidecar["trusted"] == trust["trusted"] and sidecar["trust_reasons"] == trust["reasons"]


def test_lerobot_export_without_its_environment_says_how_to_make_it(small_run, tmp_path, monkeypatch, capsys):
    fleet, run = small_run
    monkeypatch.setenv("HETERO_IL_LEROBOT_PYTHON", str(tmp_path / "nowhere" / "python"))
    out = tmp_path / "o"
    argv = ["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--top-k", "0.5"]
    assert main([*argv, "--format", "lerobot"]) == 2
    err = capsys.readouterr().err
    assert "lerobot's environment is not set up" in err and "make lerobot-env" in err
    assert not out.exists() and not list(tmp_path.glob(".*partial"))


def test_weights_in_curated_npz_follow_the_chosen_rule(small_run, tmp_path):
    fleet, run = small_run
    expertise = json.loads((run / "expertise.json").read_text())["alpha"]
    for rule in ("score", "alpha"):
        out = tmp_path / rule
        argv = ["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--top-k", "1"]
        assert main([*argv, "--weights", rule]) == 0
        with np.load(out / "curated.npz") as npz:
            ids = list(npz["demonstrator_ids"])
            expected = npz["scores"] if rule == "score" else np.array([expertise[ids[i]] for i in npz["demonstrator"]])
            np.testing.assert_allclose(npz["weights"], expected, rtol=1e-6)
        assert json.loads((out / "manifest.json").read_text())["weights"] == rule


@pytest.fixture(scope="module")
def hopper_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("hopper")
    record = ["record", "--policies", str(POLICIES), "--alphas", "0.3,0.8", "--samples", "400"]
    assert main([*record, "--out", str(root / "fleet")]) == 0
    score = ["score", "--fleet", str(root / "fleet"), "--restarts", "1", "--epochs", "10", "--lr", "1e-3"]
    assert main([*score, "--out", str(root / "run"), *UNTRUSTED]) == 0
    return root / "fleet", root / "run"


def test_minari_export_loads_with_minari_and_plays_against_the_env(hopper_run, tmp_path, monkeypatch):
    import minari

    fleet, run = hopper_run
    monkeypatch.chdir(tmp_path)
    out = Path("hopper_best")  # relative, as typed
    argv = ["export", "--fleet", str(fleet), "--run", str(run), "--out", str(out), "--top-k", "0.6"]
    assert main([*argv, "--format", "minari"]) == 0
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / out / "minari"))
    dataset = minari.load_dataset("hetero_il/hopper-best-v0")
    with np.load(out / "curated.npz") as npz:
        kept = {
            (int(d), int(e), int(s)) for d, e, s in zip(npz["demonstrator"], npz["episode"], npz["step"], strict=True)
        }
        ids = list(npz["demonstrator_ids"])
    sources = {demo: read_demo_bag(fleet / demo) for demo in ids}
    alphas = json.loads((run / "expertise.json").read_text())["alpha"]
    steps = 0
    for episode in dataset.iterate_episodes():
        n = len(episode.actions)
        assert episode.observations.shape == (n + 1, 11) and not episode.terminations.any()
        assert episode.truncations[-1] and not episode.truncations[:-1].any() and np.isnan(episode.rewards).all()
        alpha = float(episode.infos["operator_alpha"][0])
        demo = next(d for d in ids if alphas[d] == pytest.approx(alpha))
        src = sources[demo]
        rows = [
            int(np.flatnonzero((src.episodes == episode.infos["source_episode"][0]) & (src.steps == s))[0])
            for s in episode.infos["step"][: n + 1]
        ]
        rows[-1] = rows[-2] + 1  # the last observation: the step after the run
        np.testing.assert_array_equal(episode.observations, src.states[rows])
        np.testing.assert_array_equal(episode.actions, src.actions[rows[:-1]])
        assert all((ids.index(demo), int(src.episodes[r]), int(src.steps[r])) in kept for r in rows[:-1])
        steps += n
    assert 0 < steps <= len(kept)
    env = dataset.recover_environment()
    try:
        assert env.spec.id == "Hopper-v5"
        episode = next(dataset.iterate_episodes())
        env.reset(seed=0)
        for action in episode.actions[:5]:  # the recorded actions drive the task's env
            assert env.action_space.contains(action)
            env.step(action)
    finally:
        env.close()


def test_report_of_a_simulated_fleet_shows_its_best_and_worst_episodes(hopper_run, tmp_path):
    import base64
    import io
    import re

    from PIL import Image

    from hetero_il_ros.episode_clips import CLIP_STEPS, SIZE, STRIDE

    fleet, run = hopper_run
    assert main(["report", "--fleet", str(fleet), "--run", str(run), "--out", str(tmp_path / "r.html")]) == 0
    text = (tmp_path / "r.html").read_text()
    assert "<h2>Best and worst episodes</h2>" in text and "No clips" not in text
    gifs = re.findall(
        r"<img alt='(best|worst): (\w+), episode (\d+), mean f ([\d.]+)' src='data:image/gif;base64,([^']+)'", text
    )
    assert [g[0] for g in gifs] == ["best", "worst"] and float(gifs[0][3]) >= float(gifs[1][3])
    with np.load(run / "scores.npz") as npz:
        for _, demo, episode, mean, data in gifs:
            in_episode = npz[f"episodes/{demo}"] == int(episode)
            assert float(mean) == pytest.approx(float(npz[f"scores/{demo}"][in_episode].mean()), abs=0.005)
            clip = Image.open(io.BytesIO(base64.b64decode(data)))
            assert clip.size == SIZE and clip.n_frames == len(range(0, min(int(in_episode.sum()), CLIP_STEPS), STRIDE))
            first = clip.convert("RGB").tobytes()
            clip.seek(clip.n_frames - 1)
            assert clip.convert("RGB").tobytes() != first  # the body moves: each frame is its own step's pose
