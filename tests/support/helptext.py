"""The help strings of a typer app's command tree (typer.main.get_command), for tests that
check how --help renders them. Typer carries its own copy of click, so groups are told by
their `commands`, not by click.Group."""


def walk(cmd, path: tuple = ()):
    """(path, command) for cmd and every command under it: ((), app), (("review",), review), ..."""
    yield path, cmd
    for name, sub in (getattr(cmd, "commands", None) or {}).items():
        yield from walk(sub, (*path, name))


def help_strings(cmd):
    """(where, text) for each command's help and each of its parameters'."""
    for path, c in walk(cmd):
        where = " ".join(path) or c.name
        yield where, c.help or ""
        for p in c.params:
            yield f"{where} {p.name}", getattr(p, "help", None) or ""


def markup_losses(cmd) -> list[str]:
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
