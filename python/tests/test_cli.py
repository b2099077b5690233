"""The `derain` command line: a subcommand loads only its own module (torch stays out of `derain data`),
and every subcommand is still listed and reachable."""

from __future__ import annotations

import subprocess
import sys

import pytest

from derain.cli import SUBCOMMANDS, chosen_command, main


def test_a_data_command_does_not_import_torch(tiny_recording):
    code = (
        "import sys; from derain.cli import main; "
        f"rc = main(['data', 'inspect', {str(tiny_recording)!r}, '--quick']); "
        "print(rc, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-1] == "0 False"


def test_every_subcommand_is_listed_and_the_chosen_one_is_registered(capsys):
    assert chosen_command(["--help"]) == "" and chosen_command(["-h", "eval", "--split", "test"]) == "eval"
    assert main([]) == 2
    listed = capsys.readouterr().out
    assert all(name in listed for name, _, _ in SUBCOMMANDS)
    for name, _, _ in SUBCOMMANDS:  # the chosen module's own parser, with its options and commands
        with pytest.raises(SystemExit) as done:
            main([name, "--help"])
        assert done.value.code == 0
        usage = capsys.readouterr().out.splitlines()[0]
        assert usage.startswith(f"usage: derain {name} [-h] ") and usage != f"usage: derain {name} [-h]"
