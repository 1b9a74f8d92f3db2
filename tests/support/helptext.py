"""The help strings of a click command tree, for tests that check how --help renders them."""

import click


def commands(group: click.Group, prefix: tuple = ()):
    """Every command path under group: ("review",), ("review", "list"), ..."""
    for name, cmd in group.commands.items():
        yield (*prefix, name)
        if isinstance(cmd, click.Group):
            yield from commands(cmd, (*prefix, name))


def help_strings(cmd: click.Command, name: str = ""):
    """(where, text) for the command's help and each parameter's, recursively."""
    yield name or cmd.name, cmd.help or ""
    for p in cmd.params:
        yield f"{name} {p.name}", getattr(p, "help", None) or ""
    if isinstance(cmd, click.Group):
        for sub, c in cmd.commands.items():
            yield from help_strings(c, f"{name} {sub}".strip())


def markup_losses(cmd: click.Command) -> list[str]:
    """Help strings that rich markup (typer's --help) would change beyond its escapes: a
    [word] read as a style tag vanishes, an unmatched [/WORD] raises at --help."""
    from rich.errors import MarkupError
    from rich.text import Text

    bad = []
    for where, text in help_strings(cmd):
        try:
            if Text.from_markup(text).plain != text.replace("\\[", "["):
                bad.append(f"{where}: {text[:80]!r}")
        except MarkupError as e:
            bad.append(f"{where}: {e}")
    return bad
