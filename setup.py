"""Install structpose_ros as an ament_python package (colcon) or into a plain virtualenv (pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "structpose_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    python_requires=">=3.10",
    # Ranges a Jazzy machine (Ubuntu 24.04, Python 3.12) can meet; the exact versions used
    # here and in CI are pinned in constraints.txt.
    install_requires=[
        "numpy>=1.24",
        "opencv-python-headless>=4.6",
        "torch>=2.1",
        "torchvision>=0.16",
        "mcap>=1.1",
        "mcap-ros2-support>=0.5",
        "rosbags>=0.10",
        "tqdm>=4.60",
        "matplotlib>=3.5",
        "pyyaml>=5.4",
    ],
    extras_require={
        # rclpy and the message packages as wheels, for machines without a ROS install.
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        # Test-only tools, among them independent checkers of the bags we write.
        # colcon + ament_package build the package in a temporary workspace in a test.
        # pytest-xdist runs the suite on several worker processes (README's test command).
        "test": ["pytest>=7.3", "pytest-xdist>=3", "ruff>=0.5", "pymcap-cli>=0.30",
                 "colcon-common-extensions>=0.3", "ros-jazzy-ament-package",
                 "mypy>=1.10", "import-linter>=2.0"],
    },
    zip_safe=True,
    maintainer="structpose_ros developers",
    maintainer_email="structpose@example.com",
    description="Direct camera relocalisation (structure-aware pose regression) for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "structpose = structpose_ros.tools.cli:main",
            "relocalize = structpose_ros.node.main:main",
            "relocalize_lifecycle = structpose_ros.node.main:main_lifecycle",
        ],
    },
)
