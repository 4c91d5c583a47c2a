"""The command modules import downward only: no two of them import each other (issue 10)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / 'needle_steering'
COMMANDS = {'cli', 'run_cli', 'replay', 'report_cli', 'simulate', 'bench'}


def _imported_commands(module: str) -> set[str]:
    tree = ast.parse((PACKAGE / f'{module}.py').read_text(encoding='utf8'))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                found.add(node.module.split('.')[0])
            else:
                found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or '').startswith(
                'needle_steering.'):
            found.add(node.module.split('.')[1])
    return found & COMMANDS - {module}


def test_only_cli_imports_other_commands():
    from needle_steering import cli

    imports = {module: _imported_commands(module) for module in COMMANDS}
    # The top: it registers every subcommand, importing only the chosen one's module.
    registered = {module for _, _, module in cli._COMMANDS}
    assert registered | imports['cli'] >= COMMANDS - {'cli'}
    for module in COMMANDS - {'cli'}:
        assert imports[module] == set(), (module, imports[module])


def test_quaternions_through_scipy_rotation():
    source = (PACKAGE / 'ros' / 'conversions.py').read_text(encoding='utf8')
    assert 'Rotation.from_matrix' in source and 'Rotation.from_quat' in source
    assert '_shepperd' not in source
