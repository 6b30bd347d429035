"""The contracts hold: one list of phases and statuses (messages = code), and imports that only run downwards."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from hetero_il_msgs.msg import FleetExpertise, ScorerStatus, TrainerProgress

from hetero_il_ros.app.contracts import AlignmentStatus, ScorerPhase, TrainerPhase

PACKAGE = Path(__file__).resolve().parents[1] / "hetero_il_ros"


def constants(msg_type, prefix: str) -> set[str]:
    return {getattr(msg_type, name) for name in dir(msg_type) if name.startswith(prefix) and name.isupper()}


def test_message_constants_are_the_code_s_phases_and_statuses():
    assert constants(FleetExpertise, "ALIGNMENT_") == {s.value for s in AlignmentStatus}
    assert len(AlignmentStatus) == 6
    assert constants(ScorerStatus, "PHASE_") == {p.value for p in ScorerPhase}
    assert constants(TrainerProgress, "PHASE_") == {p.value for p in TrainerPhase} - {TrainerPhase.WAITING}
    assert "dopt_frozen" in TrainerProgress.get_fields_and_field_types()


def imports_of(path: Path, prefix: str | tuple[str, ...] = "hetero_il_ros") -> set[str]:
    """Every module under `prefix` that `path` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m.startswith(prefix)}


def module_graph() -> dict[str, set[str]]:
    modules = {
        ".".join(("hetero_il_ros", *p.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__"): p
        for p in PACKAGE.rglob("*.py")
    }
    return {name: imports_of(path) & modules.keys() for name, path in modules.items()}


def reaches(graph: dict[str, set[str]], start: str, goal: str) -> bool:
    seen, todo = set(), [start]
    while todo:
        for nxt in graph[todo.pop()] - seen:
            if nxt == goal:
                return True
            seen.add(nxt)
            todo.append(nxt)
    return False


@pytest.mark.parametrize("face", ["cli", "pipeline", "cli_curation"])
def test_no_import_cycle_through_the_command_line_faces(face):
    graph = module_graph()
    assert not reaches(graph, f"hetero_il_ros.{face}", f"hetero_il_ros.{face}")


def test_the_application_layer_imports_no_ros_and_no_face():
    graph = module_graph()
    for path in (PACKAGE / "app").glob("*.py"):
        name = f"hetero_il_ros.app.{path.stem}".removesuffix(".__init__")
        faces = {m for m in graph[name] if m.split(".")[1] in ("nodes", "cli", "pipeline", "cli_curation")}
        assert not faces, f"{name} imports {faces}"
        assert not imports_of(path, ("rclpy", "rcl_interfaces", "hetero_il_msgs")), name


def loaded_after_import(module: str) -> set[str]:
    code = f"import sys, {module}; print(' '.join(sys.modules))"
    return set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split())


def test_console_and_trainer_do_not_load_the_scorer_for_its_names():
    for light in ("hetero_il_ros.nodes.alignment_console", "hetero_il_ros.nodes.ingest"):
        loaded = loaded_after_import(light)
        assert "torch" not in loaded and "hetero_il_ros.core.em" not in loaded, light
    assert "hetero_il_ros.nodes.scorer" not in loaded_after_import("hetero_il_ros.nodes.trainer")


def test_the_report_explains_every_alignment_status():
    from hetero_il_ros.report import ALIGNMENT_VERDICTS

    assert set(ALIGNMENT_VERDICTS) == set(AlignmentStatus)


@pytest.mark.parametrize("module", ["hetero_il_ros.app.scoring", "hetero_il_ros.app.training"])
def test_the_sessions_run_without_ros(module):
    loaded = loaded_after_import(module)
    assert not {m for m in loaded if m.startswith(("rclpy", "hetero_il_msgs"))}
