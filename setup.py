"""ament_python package definition (colcon build + ros2 run) that also pip-installs into a venv."""
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "plcbf_ros"
HERE = Path(__file__).resolve().parent


def requirements():
    """Dependencies are declared once, in requirements.txt; ROS wheels go to the 'ros' extra."""
    lines = [ln.split("#")[0].strip() for ln in (HERE / "requirements.txt").read_text().splitlines()]
    lines = [ln for ln in lines if ln]
    core = [ln for ln in lines if not ln.startswith("ros-") and not ln.startswith("pytest")]
    ros = [ln for ln in lines if ln.startswith("ros-")]
    test = [ln for ln in lines if ln.startswith("pytest")]
    return core, ros, test


CORE, ROS, TEST = requirements()

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=CORE,
    extras_require={"ros": ROS, "test": TEST},
    zip_safe=True,
    maintainer="plcbf_ros developers",
    maintainer_email="dev@plcbf-ros.invalid",
    description="Policy Library Control Barrier Function (PL-CBF) runtime safety filter for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "safety_filter = plcbf_ros.nodes.safety_filter:main",
            "simulator = plcbf_ros.nodes.simulator:main",
            "nominal_planner = plcbf_ros.nodes.nominal_planner:main",
            "command_relay = plcbf_ros.nodes.relay:main",
            "twist_adapter = plcbf_ros.nodes.twist_adapter:main",
            "plcbf-launch = plcbf_ros.launch.cli:main",
            "plcbf-eval = plcbf_ros.experiments.cli:main",
            "plcbf-replay = plcbf_ros.replay.cli:main",
            "plcbf-record = plcbf_ros.ros.record_cli:main",
            "plcbf-golden = plcbf_ros.replay.golden:main",
            "plcbf-demo = plcbf_ros.experiments.demo:main",
            "plcbf-policies = plcbf_ros.policies.catalogue:main",
        ],
    },
)
