from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "hetero_il_ros"


def shipped_data() -> list[tuple[str, list[str]]]:
    """bags/ (demonstrator checkpoints, the default fleet) installed under share/, folder by folder."""
    groups: dict[str, list[str]] = {}
    for f in sorted(Path("bags").rglob("*")):
        if f.is_file() and not f.name.startswith("."):
            groups.setdefault(f"share/{PACKAGE}/{f.parent.as_posix()}", []).append(f.as_posix())
    return list(groups.items())


def requirements(name: str) -> list[str]:
    """The pinned requirements of one file, for an extra (the file stays the one list of them)."""
    lines = (line.split("#")[0].strip() for line in Path(name).read_text().splitlines())
    return [line for line in lines if line]


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        *shipped_data(),
    ],
    install_requires=["setuptools"],
    extras_require={"viewer": requirements("requirements-viewer.txt")},  # the live view, hetero_il_ros/viewer.py
    zip_safe=False,
    maintainer="hetero_il_ros developers",
    maintainer_email="dev@hetero-il-ros.local",
    description="Expertise estimation, optimality scoring and imitation from heterogeneous demonstrator fleets",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            f"hetero-il = {PACKAGE}.cli:main",
            f"ingest = {PACKAGE}.nodes.ingest:main",
            f"scorer = {PACKAGE}.nodes.scorer:main",
            f"oracle = {PACKAGE}.nodes.oracle:main",
            f"trainer = {PACKAGE}.nodes.trainer:main",
            f"alignment_console = {PACKAGE}.nodes.alignment_console:main",
        ],
    },
)
