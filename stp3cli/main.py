"""The `stp3` command: a click group whose subcommands live one per module and load lazily."""

from __future__ import annotations

import importlib
import logging
import sys

import click

from stp3.errors import UserError

# name -> "module:attribute"; each module defines one click command
COMMANDS = {
    "synth": "stp3cli.synth:synth",
    "check-dataset": "stp3cli.check_dataset:check_dataset",
    "preprocess": "stp3cli.preprocess:preprocess",
    "train": "stp3cli.train:train",
    "eval": "stp3cli.eval:eval_cmd",
    "predict": "stp3cli.predict:predict",
    "demo": "stp3cli.demo:demo",
    "drive": "stp3cli.drive:drive",
    "import-checkpoint": "stp3cli.import_checkpoint:import_checkpoint",
}


class LazyGroup(click.Group):
    """Imports a subcommand's module only when that subcommand (or the command list) is asked for."""

    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        target = COMMANDS.get(name)
        if target is None:
            return None
        module, attr = target.split(":")
        return getattr(importlib.import_module(module), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("-v", "--verbose", is_flag=True, help="Log at INFO level.")
@click.pass_context
def cli(ctx, debug, verbose):
    """ST-P3 toolkit: synthetic nuScenes world, preprocessing, training, evaluation and prediction."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


def main(argv=None):
    """Entry point: runs the group and turns bad-input exceptions into one line and a non-zero exit."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        cli.main(args=argv, prog_name="stp3", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except UserError as e:  # ConfigError, CacheError, ... are UserErrors
        if debug:
            raise
        click.echo(f"error: {e}", err=True)
        sys.exit(getattr(e, "exit_code", 2))
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
    except Exception as e:  # unexpected: still one line unless --debug
        if debug:
            raise
        click.echo(f"error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", err=True)
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    main()
