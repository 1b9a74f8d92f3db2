"""doughbuild.cli: every command's --help renders, as written."""

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from doughbuild.cli import app
from tests.support.helptext import markup_losses, walk

COMMANDS = [path for path, _ in walk(get_command(app))]


def test_every_command_is_listed():
    assert {"build", "status", "why", "log", "clean", "params", "publish", "verify", "gc", "schema",
            "demo", "report", "review", "inspect", "bag"} <= {c[0] for c in COMMANDS if c}


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c) or "doughbuild")
def test_help_renders(cmd):
    r = CliRunner().invoke(app, [*cmd, "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "Usage" in r.output and "Traceback" not in r.output


def test_help_text_survives_rich_markup():
    # EPISODE[/STATE] read as a closing tag made `why --help` crash; a [word] would vanish as a style
    assert markup_losses(get_command(app)) == []
    r = CliRunner().invoke(app, ["why", "--help"], env={"COLUMNS": "200"})
    assert "EPISODE[/STATE] [STAGE]" in r.output
