"""Where the shipped scenarios are (``config/``): the source tree's, or the install's ``share/vbi_twin/config``.
A neutral module: the command line, the warm-up and the ROS launcher all read it."""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ['CONFIG_DIR']


def _config_dir() -> Path:
    """The shipped scenarios: ``config/`` of the source tree, else ``share/vbi_twin/config``."""
    source = Path(__file__).resolve().parents[1] / 'config'
    if (source / 'lin_trethewey_1990_undamped.yaml').is_file():
        return source
    try:  # a colcon / ament install
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('vbi_twin')) / 'config'
    except Exception:  # not installed with ament, or ament_index_python absent
        return Path(sys.prefix) / 'share' / 'vbi_twin' / 'config'


CONFIG_DIR = _config_dir()
