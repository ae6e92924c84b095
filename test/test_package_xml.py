"""package.xml names every ROS package and Python library the code imports."""

import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Import name -> rosdep key of the Python libraries (None: pip only, see package.xml).
PYTHON_KEYS = {"numpy": "python3-numpy", "cv2": "python3-opencv", "torch": "python3-torch",
               "torchvision": "python3-torchvision", "yaml": "python3-yaml",
               "tqdm": "python3-tqdm", "matplotlib": "python3-matplotlib", "mcap": None,
               "mcap_ros2": None, "rosbags": None,
               # lz4 and zstandard come with mcap (its chunk compressions)
               "lz4": None, "zstandard": None}


def _imported_top_level_modules() -> set[str]:
    names = set()
    for path in (ROOT / "structpose_ros").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - {"structpose_ros"}


def test_every_imported_package_is_an_exec_depend():
    depends = {e.text for e in ET.parse(ROOT / "package.xml").getroot().iter("exec_depend")}
    missing = []
    for name in sorted(_imported_top_level_modules()):
        if name in PYTHON_KEYS:
            key = PYTHON_KEYS[name]
        elif name == "rclpy" or name.endswith(("_msgs", "_srvs", "_interfaces")):
            key = name
        else:
            missing.append(f"{name} (unknown import: add it to PYTHON_KEYS and package.xml)")
            continue
        if key is not None and key not in depends:
            missing.append(f"{name} -> {key}")
    assert not missing, missing
