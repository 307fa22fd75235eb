"""`lmuav`: one command-line tool for every service and job. Each feature adds its sub-app here."""

from __future__ import annotations

import logging
import sys

import typer
from rich.console import Console
from rich.markup import escape

from lmuav.errors import UserError

app = typer.Typer(
    help="Flying ground control points: light-marker UAV, observer pipeline, GCP store, landing recognition.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
err_console = Console(stderr=True)


def _register() -> None:
    """Sub-apps and commands of each feature (imported here so `lmuav --help` lists everything)."""
    from lmuav.code_cli import app as code_app

    app.add_typer(code_app, name="code")
    from lmuav.led_cli import app as led_app

    app.add_typer(led_app, name="led")
    from lmuav.viz_cli import viz

    app.command("viz")(viz)
    from lmuav import launcher

    launcher.register(app)
    from lmuav.mcap_cli import mcap_app

    app.add_typer(mcap_app, name="mcap")
    from lmuav.landing_cli import landing_app

    app.add_typer(landing_app, name="landing")
    from lmuav.sim.cli import sim_app

    app.add_typer(sim_app, name="sim")
    from lmuav.dataset_cli import dataset_app

    app.add_typer(dataset_app, name="dataset")
    from lmuav.decode_cli import decode_command
    from lmuav.eval_cli import eval_command

    app.command("decode")(decode_command)
    app.command("eval")(eval_command)
    from lmuav.demo import demo_command

    app.command("demo")(demo_command)
    from lmuav.replay import replay_command

    app.command("replay")(replay_command)
    from lmuav.roi_cli import register as register_roi

    register_roi(app)
    from lmuav.gcp_cli import app as gcp_app

    app.add_typer(gcp_app, name="gcp")


_register()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        app()
    except UserError as exc:
        # one line whatever the terminal width; a path with [brackets] is not markup
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
