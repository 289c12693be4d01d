"""vbi_twin: a digital twin of a bridge under moving vehicles.

Modal FE bridge integrated by the precise integration method (``vbi_twin.model``), YAML scenarios
(``vbi_twin.scenario``), the ``vbi-twin`` command (``vbi_twin.cli``), figures (``vbi_twin.plots``),
rosbag2 tools (``vbi_twin.bags``) and ROS 2 nodes (``vbi_twin.ros``).
"""

__version__ = '0.1.0'

__all__ = ['__version__']
