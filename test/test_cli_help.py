"""``--help`` of ``structpose`` and of every subcommand: exit 0, a usage line, no traceback.

The subcommands come from the CLI's own registry (``COMMANDS``), so a new one is covered
without touching this file; the groups of nested commands ("bench") are asked too. All run
in this process (``main`` with the arguments, ``SystemExit`` caught), not as subprocesses.
"""

import pytest

from structpose_ros.tools.cli import COMMANDS, main

GROUPS = sorted({name.split(" ")[0] for name in COMMANDS if " " in name})
CASES = [([], "structpose"), (["--help"], "structpose"), (["-h"], "structpose")] + \
    [([*name.split(" "), "--help"], f"structpose {name}") for name in COMMANDS] + \
    [([group, "--help"], f"structpose {group}") for group in GROUPS]


def _help(argv: list[str], capsys) -> tuple[object, str, str]:
    try:
        code: object = main(argv)
    except SystemExit as exc:  # argparse's --help exits
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("argv,prog", CASES, ids=[" ".join(a) or "(none)" for a, _ in CASES])
def test_help_exits_0_and_prints_usage(argv, prog, capsys):
    code, out, err = _help(argv, capsys)
    assert code in (0, None), err
    assert "Traceback" not in err, err
    assert out.startswith(f"usage: {prog}"), out[:300]


def test_every_subcommand_of_a_group_is_listed_in_its_help(capsys):
    for group in GROUPS:
        _, out, _ = _help([group, "--help"], capsys)
        subs = [name.split(" ", 1)[1] for name in COMMANDS if name.startswith(group + " ")]
        assert subs and all(f"  {sub} " in out for sub in subs), out
