"""The alignment console against a real scorer process, driven by scripted answers instead of a person."""

from __future__ import annotations

import signal

from ros_harness import Client, isolate_ros
from test_nodes import FAST, Watch, write_fleet

from hetero_il_ros.pipeline import NodeProcess

isolate_ros()

from hetero_il_msgs.msg import FleetExpertise  # noqa: E402

from hetero_il_ros.nodes.alignment_console import main  # noqa: E402
from hetero_il_ros.nodes.common import LATCHED  # noqa: E402


def scripted(answers: list[str], prompts: list[str]):
    """An `input` replacement that answers in order and keeps the prompts; EOF when the script ends."""
    it = iter(answers)

    def ask(prompt: str) -> str:
        prompts.append(prompt)
        try:
            return next(it)
        except StopIteration:
            raise EOFError from None

    return ask


def test_a_no_to_every_sample_flips_the_scorer_and_end_of_input_sends_nothing(tmp_path):
    write_fleet(tmp_path / "fleet", seed=3)
    ingest = NodeProcess("ingest", {"fleet": tmp_path / "fleet"}, tmp_path)
    scorer = NodeProcess("scorer", {"output_dir": tmp_path / "out", **FAST, "verdict_timeout_s": 300.0}, tmp_path)
    client = Client()
    try:
        expertise = Watch(client, FleetExpertise, "/scorer/expertise", LATCHED)
        prompts, shown = [], []
        # "?" explains and shows the full vectors, anything else is asked again; then "n" to all 14 samples:
        # the 4 asked for and the scorer's 5 label checks of each label
        ask = scripted(["?", "maybe"] + ["n"] * 14, prompts)
        assert main(["--n", "4", "--timeout", "120"], ask=ask, show=shown.append) == 0
        text = "\n".join(shown)
        assert len(prompts) == 16 and all("is this label right? [y/n/?]" in p for p in prompts)
        assert text.count("] demo_") == 14 and "predicted" in text and "    state  [" in text and "    action [" in text
        assert "upside down" in text and "please answer y, n or ?" in text
        checks = "label checks: about 100% of 5 samples called optimal truly are"
        assert f"scorer: expert verdict: flipped (0/14 labels right; {checks}) -> labels flipped" in text
        client.spin_until(lambda: expertise.last is not None, what="the flipped expertise")
        assert expertise.last.alignment == "flipped"
        # a person who stops answering (Ctrl-D) sends nothing: the scorer keeps its flipped labels
        shown.clear()
        assert main(["--n", "4", "--timeout", "120"], ask=scripted([], []), show=shown.append) == 130
        assert shown[-1] == "aborted: no verdict sent"
        client.executor.spin_once(timeout_sec=0.5)
        assert expertise.last.alignment == "flipped" and len({m.run_id for m in expertise.msgs}) == 1
    finally:
        client.close()
        assert scorer.stop(signal.SIGTERM) == 0
        ingest.stop()
