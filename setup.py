from setuptools import find_packages, setup

PACKAGE = "hetero_il_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hetero_il_ros developers",
    maintainer_email="dev@hetero-il-ros.local",
    description="Expertise estimation, optimality scoring and imitation from heterogeneous demonstrator fleets",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            f"hetero-il = {PACKAGE}.cli:main",
        ],
    },
)
