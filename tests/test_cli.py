"""doughbuild.cli: every command's --help renders, as written."""

import json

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


def test_the_command_ends_without_teardown_but_after_its_exit_hooks_and_output(tmp_path):
    """cli.exit_now: exit hooks run, all output reaches a pipe, and the exit code is typer's."""
    import subprocess
    import sys

    code = ("import atexit, sys\natexit.register(lambda: print('hook ran', flush=True))\n"
            "from doughbuild.cli import main\nsys.argv = ['doughbuild', *sys.argv[1:]]\nmain()\n")
    out = subprocess.run([sys.executable, "-c", code, "schema", "-p", str(tmp_path / "none.yaml")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    schema, _, rest = out.stdout.rpartition("}")
    assert json.loads(schema + "}")["type"] == "object" and rest.strip() == "hook ran"
    out = subprocess.run([sys.executable, "-c", code, "build", "--jobs", "0", "-p", str(tmp_path / "none.yaml")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr and "hook ran" in out.stdout
