"""`orgdata spec`: list the built-in render specs or print one (to copy and edit)."""
from __future__ import annotations

import click

from ._common import say


@click.command(name="spec")
@click.argument("name", required=False)
def spec(name):
    """Print built-in spec NAME (paper, preview, test) as TOML, every key commented; without NAME,
    list them. Copy one to start your own: `orgdata spec paper > my.toml`."""
    import shutil
    import textwrap

    from ..spec import BUILTIN_SPECS, SpecError, builtin_spec_description, builtin_spec_text, load_spec

    if name is None:
        width = min(100, shutil.get_terminal_size((100, 24)).columns)
        for n in BUILTIN_SPECS:
            s = load_spec(n)
            click.echo(f"{n:<8} {s.image.width}x{s.image.height}, {s.job.views} views, "
                       f"{s.render.samples} spp{' + denoise' if s.render.denoise else ''}")
            click.echo(textwrap.fill(builtin_spec_description(n), width, initial_indent=" " * 9,
                                     subsequent_indent=" " * 9))
        click.echo("\n`orgdata spec NAME` prints one (every key commented) to copy and edit.")
        return
    try:
        click.echo(builtin_spec_text(name), nl=False)
    except SpecError as e:
        raise click.UsageError(say(e)) from None
