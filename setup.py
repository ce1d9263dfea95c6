from glob import glob

from setuptools import find_packages, setup

PACKAGE = "sero_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["sero_ros", "sero_ros.*", "sim_bridge", "sim_bridge.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/checkpoints", glob("checkpoints/*.safetensors")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="sero_ros developers",
    description="SeRO: self-supervised recovery from out-of-distribution states, for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "sero = sero_ros.cli:main",
            "policy_node = sero_ros.nodes.policy_node:main",
            "ood_monitor_node = sero_ros.nodes.ood_monitor_node:main",
            "learner_node = sero_ros.nodes.learner_node:main",
            "sim_bridge_node = sim_bridge.sim_bridge_node:main",
        ],
    },
)
