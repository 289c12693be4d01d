"""Exit codes and DDS-domain isolation shared by the launcher and the nodes (no rclpy import, so the
``vbi-twin`` command line can register ``twin`` without loading ROS)."""

from __future__ import annotations

import os

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def domain_id_from_pid(pid: int | None = None) -> int:
    """A ROS_DOMAIN_ID in 1..101 derived from a process id (for isolated runs and tests)."""
    return (pid if pid is not None else os.getpid()) % 101 + 1
