"""Thin command-line front end. Each command lives in its own module and is imported only
when it runs, so ``orgdata --help`` stays fast and never imports bpy or torch; each command
imports the library inside its function (the lazy imports of this room), so ``orgdata CMD
--help`` loads no numpy, pyarrow or torch either."""
from __future__ import annotations

import importlib
import sys

import click

from ._common import EXIT_STATUS, SetupFailed, missing_extra_message, say

#: command name → "module:function" (a click.Command) inside orgdata.cli
COMMANDS = {
    "render": "render:render",
    "plan": "cluster:plan",
    "merge": "cluster:merge",
    "validate": "validate:validate",
    "preview": "preview:preview",
    "stats": "stats:stats",
    "export": "export:export",
    "reconstruct": "reconstruct:reconstruct",
    "eval": "evaluate:evaluate",
    "train": "train:train",
    "predict": "predict:predict",
    "shadow": "shadow:shadow",
    "spec": "spec:spec",
    "compose": "compose:compose",
    "qc": "qc:qc",
    "credits": "credits:credits",
    "repair": "repair:repair",
    "ls": "ls:ls",
    "migrate": "migrate:migrate",
    "view": "view:view",
}

_HELP = {
    "render": "Render mesh folders or an object table into a sharded Parquet dataset.",
    "plan": "Write the deterministic object→shard plan of a render.",
    "merge": "Combine rendered slices into one dataset manifest.",
    "validate": "Check a dataset: manifest, schema, values and physics.",
    "preview": "Draw a contact sheet of dataset views.",
    "stats": "Counts and distributions of a dataset.",
    "export": "Write one view as PNG/EXR files, or a split's images for an external estimator.",
    "reconstruct": "Camera, depth and point cloud of one view.",
    "eval": "Compare predictions with ground truth (the paper's metrics).",
    "train": "Train the ORG network on shards.",
    "predict": "Run a trained network on images.",
    "shadow": "Cast ground-touching shadows and reflections.",
    "spec": "List the built-in render specs or print one to copy.",
    "compose": "Put an object into a photo in its perspective, with its shadow.",
    "qc": "Apply quality rules; write the keep/split view index.",
    "credits": "Write the attribution list of a dataset, by licence.",
    "repair": "Rebuild a lost or damaged manifest.json from the shards.",
    "ls": "List a dataset's views (OBJECT_ID:VIEW, what --row takes) or objects.",
    "migrate": "Convert a dataset of an older format (3, 4) into the current one, in a new folder.",
    "view": "Browse a dataset (or predictions against it) in a web browser, read-only.",
}


class LazyGroup(click.Group):
    """Commands imported on demand; one way of ending for all of them (:data:`EXIT_STATUS`)."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.UsageError as e:
            # One line: what is wrong and where the help is (click prints the usage block too).
            where = e.ctx.command_path if e.ctx is not None else (prog_name or "orgdata")
            msg = " ".join(e.format_message().split())
            click.echo(f"Error: {msg} (see '{where} --help')", err=True)
            sys.exit(2)
        except click.ClickException as e:
            e.show()
            sys.exit(e.exit_code)
        except click.Abort:
            click.echo("Aborted.", err=True)
            sys.exit(1)
        except ImportError as e:
            msg = missing_extra_message(e)
            if msg is None:
                raise
            click.echo(f"Error: {msg}", err=True)
            sys.exit(2)
        except BrokenPipeError:  # `orgdata ... | head`
            sys.stderr.close()
            sys.exit(1)
        except OSError as e:  # a file system that refuses (permissions, a full disk): no traceback
            click.echo(f"Error: {say(e)}", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)

    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        target = COMMANDS.get(name)
        if target is None:
            return None
        mod_name, attr = target.split(":")
        try:
            mod = importlib.import_module(f"orgdata.cli.{mod_name}")
        except ModuleNotFoundError as e:
            if e.name == f"orgdata.cli.{mod_name}":
                return _missing(name)
            raise
        return getattr(mod, attr)

    def format_commands(self, ctx, formatter):
        rows = [(n, _HELP.get(n, "")) for n in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


def _missing(name):
    @click.command(name=name, help=_HELP.get(name, ""))
    def cmd():
        raise SetupFailed(f"'{name}' is not available in this build")
    return cmd


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]}, epilog=EXIT_STATUS)
@click.version_option(package_name="orgdata")
def main():
    """orgdata: object-ground reconstruction data (pixel height + perspective fields)."""


if __name__ == "__main__":  # pragma: no cover
    main()
