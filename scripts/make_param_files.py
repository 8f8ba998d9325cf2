"""
Write config/<node>.yaml for every node from the nodes' parameter tables.

The tables in quad_cbf_ros/nodes/*.py (defaults taken from the core's
dataclasses) are the one source of defaults; this script renders them as
commented ROS 2 parameter files, and test/test_nodes.py checks the
committed files still match. Each file is keyed ``/**:`` (every node name
in every namespace: the file is handed to one node), so it applies in a
namespace too: rcl matches a key ``cbf_filter:`` to ``/cbf_filter`` only,
and a node started with ``-r __ns:=/quad1`` would run on its defaults.
Run after changing a parameter::

    python scripts/make_param_files.py
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from quad_cbf_ros.nodes.param_tables import NODE_PARAMETER_FILES  # noqa: E402


#: the key of every file: any node in any namespace (the file is given to one node)
NODE_KEY = '/**'


def fmt(value):
    """Format a parameter value as YAML."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return f"'{value}'"
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(fmt(v) for v in value) + ']'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def render(node, table, intro):
    """Return the YAML text of one node's parameter file."""
    lines = [f'# {line}' if line else '#' for line in intro.splitlines()]
    lines += [f"# Keyed '{NODE_KEY}': any node name, any namespace (-r __ns:=/quad1 too);",
              f"# a key '{node}' would match /{node} only.",
              f'{NODE_KEY}:', '  ros__parameters:']
    for name, (default, description) in table.items():
        lines.append(f'    # {description}')
        lines.append(f'    {name}: {fmt(default)}')
    return '\n'.join(lines) + '\n'


def main():
    """Write every node's file into config/."""
    for fname, (node, table, intro) in NODE_PARAMETER_FILES.items():
        path = os.path.join(ROOT, 'config', fname)
        with open(path, 'w', encoding='utf-8') as fh:
            fh.write(render(node, table, intro))
        print(f'wrote {path}')


if __name__ == '__main__':
    main()
