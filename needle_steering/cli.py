"""The `needle-steering` command line (../contracts/cli.md)."""

import sys


def main(argv=None) -> int:
    """Run the command line."""
    print('needle-steering: not yet implemented', file=sys.stderr)
    return 1
