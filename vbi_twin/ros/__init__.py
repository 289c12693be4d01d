"""The ROS 2 twin: bridge, vehicle and monitor nodes exchanging contact loads over DDS (docs/ros.md).

Modules: ``bridge_node``, ``vehicle_node``, ``monitor_node``, ``replay_node`` (the nodes, each with a
``main``), ``launcher`` (``run_twin(TwinOptions)``; ``vbi-twin twin`` is in :mod:`vbi_twin.cli.twin`),
``conversions`` (messages ⇄ numpy), ``topics`` (names and QoS), ``params`` (parameter specs). Importing
this package does not import rclpy; the modules do.
"""

__all__ = ['bridge_node', 'conversions', 'launcher', 'monitor_node', 'params', 'replay_node',
           'topics', 'vehicle_node']
