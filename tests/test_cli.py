"""The ``foamlab`` command: every subcommand runs its chapter's main, shows its options'
defaults, and a wrong command says what the right ones are."""
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from foamlab import cli

ROOT = Path(__file__).resolve().parents[1]


def test_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for words in cli.COMMANDS:
        assert "  " + " ".join(words) + " " in out


@pytest.mark.parametrize("words", sorted(cli.COMMANDS), ids=" ".join)
def test_each_command_shows_its_options_and_defaults(words, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main(list(words) + ["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: foamlab " + " ".join(words)), out[:200]
    if words in WITH_DEFAULTS:
        assert "(default:" in out, out


# commands with options that have defaults (ik merge has none; ik ordering is a group)
WITH_DEFAULTS = {("hands", "build"), ("datasets",), ("ik", "compare"), ("ik", "latency"), ("validate",),
                 ("virtual-lab",), ("fabricate", "mould"), ("lab", "synthetic"), ("bench",)}


def test_an_unknown_command_says_what_there_is(capsys):
    assert cli.main(["hands", "rebuild"]) == 2
    err = capsys.readouterr().err
    assert "unknown command 'hands rebuild'" in err and "hands build" in err


def test_a_bad_option_is_refused_by_the_command(capsys):
    with pytest.raises(SystemExit) as done:
        cli.main(["datasets", "--n", "many"])
    assert done.value.code == 2
    assert "invalid int value: 'many'" in capsys.readouterr().err


def test_python_dash_m_foamlab_is_the_same_command():
    out = subprocess.run([sys.executable, "-m", "foamlab", "--help"], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.strip() == cli.usage().strip()


def test_the_console_script_and_the_version_are_declared_once():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"]["foamlab"] == "foamlab.cli:main"
    assert "version" in project["dynamic"] and "version" not in project
