"""The ``vbi-twin`` command line: the one place that parses arguments and maps errors to exit codes.

- :mod:`.app` — the parser, ``simulate | modes | validate | demo`` and the error mapping (``main``);
- :mod:`.bags` — ``bag synth | compare | events | info`` and ``calibrate``; :mod:`.bag_estimate` — ``bag estimate``;
- :mod:`.sweep` — ``sweep``; :mod:`.twin` — ``twin`` (the ROS 2 co-simulation).

No module outside this package imports it.
"""

from vbi_twin.cli.app import (
                               CONFIG_DIR,
                               PLUGIN_MODULES,
                               add_scenario_arguments,
                               build_parser,
                               log,
                               main,
                               print_json,
                               scenario_from_args,
                               scenario_overrides,
)

__all__ = ['CONFIG_DIR', 'PLUGIN_MODULES', 'add_scenario_arguments', 'build_parser', 'log', 'main', 'print_json',
           'scenario_from_args', 'scenario_overrides']
