"""ament_python package setup for posegraph_ros (also installable with pip)."""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "posegraph_ros"

# One entry point per command-line tool. The underscore name of the node is the
# executable `ros2 run posegraph_ros posegraph_node` looks for in lib/posegraph_ros.
CONSOLE_SCRIPTS = [
    "posegraph-optimize = posegraph_ros.offline.optimize_cli:main",
    "posegraph-bench = posegraph_ros.bench.solver:main",
    "posegraph-bench-online = posegraph_ros.bench.online:main",
    "posegraph-simulate = posegraph_ros.offline.simulate:main",
    "posegraph-node = posegraph_ros.ros.node:main",
    "posegraph_node = posegraph_ros.ros.node:main",
    "posegraph-replay = posegraph_ros.offline.replay:main",
    "posegraph-record = posegraph_ros.ros.record:main",
    "posegraph-play = posegraph_ros.ros.play:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/rviz", glob("rviz/*.rviz")),
        (f"share/{PACKAGE}/graphs", glob("test/data/graphs/*.g2o")),
        # Each bundled bag directory lands in share/posegraph_ros/bags/<name>/.
        *[
            (f"share/{PACKAGE}/{d}", sorted(glob(f"{d}/*")))
            for d in sorted(glob("bags/*"))
            if Path(d).is_dir()
        ],
    ],
    install_requires=["setuptools"],
    extras_require={"bench": ["gtsam==4.3.0"]},
    zip_safe=True,
    maintainer="posegraph_ros maintainers",
    maintainer_email="posegraph-ros@example.com",
    description="2D pose-graph SLAM back end for ROS 2 Jazzy",
    license="Apache-2.0",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
