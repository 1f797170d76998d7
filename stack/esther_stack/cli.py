"""The ``esther`` command: operations, calibration, simulation and benchmarks."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    name="esther",
    help=(
        "ESTHER: an autonomous wheelchair tennis robot.\n\n"
        "Run a service (service, router); operate the robot (status, mode, estop, doctor); "
        "calibrate rigs (calibrate); simulate (sim); record and replay (record, play, detect, "
        "replay); measure (bench)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks: each prints its figures and writes them as JSON.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def fail(msg: str, code: int = 2) -> typer.Exit:
    """Print a one-line error and return the Exit to raise."""
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(code)


def _installed_services() -> list[str]:
    from esther_shared.runtime import services

    return sorted(services())


@app.command(context_settings={"allow_extra_args": False})
def service(
    name: Annotated[str, typer.Argument(help="service to run: " + ", ".join(sorted(_installed_services())))],
    config: Annotated[Path | None, typer.Option("--config", "-c", help="settings file (YAML or JSON)")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="override a setting: KEY=VALUE (repeatable)")] = None,
    insecure: Annotated[bool, typer.Option("--insecure", help="allow plaintext endpoints even where the settings "
                                           "require TLS (bus.require_tls, a court)")] = False,
) -> None:
    """Run one service alone over zenoh, until Ctrl-C or SIGTERM."""
    from esther_shared import runtime
    from esther_shared.config import ConfigError, load_settings
    from esther_shared.logs import setup_logging

    try:
        cls = runtime.load_node_class(name)
        settings = load_settings(cls.settings_model, config, set_ or [])
        runtime.check_transport(settings.bus, insecure)
    except (ConfigError, KeyError, TypeError) as exc:
        raise fail(str(exc).strip('"')) from None
    setup_logging(cls.service, settings.instance, settings.log_level)
    runtime.exit_process(runtime.run(cls, settings, insecure=insecure))


@app.command()
def router(
    listen: Annotated[list[str] | None, typer.Option("--listen", help="endpoint, e.g. tcp/0.0.0.0:7447")] = None,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="router settings file (YAML or JSON): "
                                                "listen, tls, acl, require_tls")] = None,
    insecure: Annotated[bool, typer.Option("--insecure", help="allow plaintext endpoints where require_tls")] = False,
) -> None:
    """Run a zenoh router in this process (local and simulated runs; a court's with tls and acl)."""
    import json
    import signal
    import threading

    from esther_shared.bus.settings import RouterSettings, plaintext
    from esther_shared.bus.zenoh_bus import Router
    from esther_shared.config import ConfigError, load_settings

    try:
        settings = load_settings(RouterSettings, config, [f"listen={json.dumps(listen)}"] if listen else [])
    except ConfigError as exc:
        raise fail(str(exc).strip('"')) from None
    if settings.require_tls and not insecure and plaintext(settings.listen):
        raise fail(f"plaintext endpoint(s) {', '.join(plaintext(settings.listen))} where require_tls is set: "
                   "listen on tls/ with tls files (esther certs init), or pass --insecure explicitly")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        r = Router(settings)
    except Exception as exc:
        raise fail(f"cannot start the router on {settings.listen}: {exc}") from None
    typer.echo(f"router listening on {', '.join(settings.listen)}", err=True)
    with r:
        while not stop.wait(0.5):
            pass


def _register() -> None:
    """Commands defined in their own modules add themselves to ``app`` and ``bench_app``."""
    from esther_stack.commands import COMMAND_MODULES

    for mod in COMMAND_MODULES:
        __import__(f"esther_stack.commands.{mod}")


_register()


def expected_error(exc: BaseException) -> str | None:
    """One line for an error a user's input causes (a bad file, a bad setting, a bad message); None
    for anything else, which is a bug and keeps its traceback."""
    import json

    import yaml
    from pydantic import ValidationError

    from esther_shared.config import ConfigError
    from esther_shared.schemas import MessageError

    if isinstance(exc, ValidationError):
        err = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "<input>"
        return f"invalid {exc.title}: {where}: {err.get('msg', 'invalid')}"
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    if isinstance(exc, ConfigError | MessageError | OSError | UnicodeDecodeError | json.JSONDecodeError
                  | yaml.YAMLError):
        return " ".join(str(exc).split())
    return None


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as exc:
        msg = expected_error(exc)
        if msg is None:
            raise
        typer.echo(f"error: {msg[:500]}", err=True)
        sys.exit(2)
