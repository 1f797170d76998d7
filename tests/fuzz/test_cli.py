"""Every `esther` command given bad arguments and bad files: a clear one-line error, a non-zero exit,
never a traceback. Commands are walked from the CLI itself (every command and subcommand); each
file it reads gets a missing file, an empty one, garbage YAML, garbage JSON, JSON of the wrong
schema, a directory, non-UTF-8 bytes and a path through a regular file (the tests run as root,
for whom a chmod 000 file stays readable); each file it writes gets a path it cannot create.
"""

from __future__ import annotations

import contextlib
import io
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import typer

from esther_stack import cli

# Parameters that name a file or folder the command reads, and ones it writes.
READS = {"config", "scenario_file", "rig_config", "src", "detections", "source", "box", "rail", "extrinsics",
         "certs"}
WRITES = {"out", "json_out", "png", "report"}
# Plausible values for what a command requires, so that the bad one is what it trips on.
REQUIRED = {"name": "fusion", "target": "idle", "rig": "rig1", "plane_x": "0.5", "out": "{tmp}/out.jsonl",
            "src": "{tmp}/missing.mcap", "detections": "{tmp}/missing.jsonl", "source": "{tmp}/missing",
            "rig_config": "{tmp}/missing.yaml"}
# Commands that reach for a router: they get an endpoint nobody listens on, so they fail fast.
CONNECT = "tcp/127.0.0.1:9"
TIME_LIMIT_S = 20


def _commands() -> Iterator[tuple[list[str], Any]]:
    def walk(c: Any, path: list[str]) -> Iterator[tuple[list[str], Any]]:
        if hasattr(c, "commands"):
            for name, sub in sorted(c.commands.items()):
                yield from walk(sub, [*path, name])
        else:
            yield path, c

    yield from walk(typer.main.get_command(cli.app), [])


COMMANDS = list(_commands())


def bad_files(tmp: Path) -> dict[str, Path]:
    (tmp / "empty.yaml").write_bytes(b"")
    (tmp / "garbage.yaml").write_bytes(b"key: [unclosed\n  - : : {\n\t\x00tab")
    (tmp / "garbage.json").write_bytes(b'{"a": 1,, ]')
    (tmp / "schema.json").write_bytes(b'{"no_such_field": 1, "bus": 7, "trials": "many"}')
    (tmp / "binary.yaml").write_bytes(b"\xff\xfe\x00\x81garbage\xc3\x28")
    (tmp / "adir").mkdir(exist_ok=True)
    (tmp / "afile").write_text("x")
    return {"missing": tmp / "nope" / "missing.yaml", "empty": tmp / "empty.yaml", "garbage_yaml": tmp / "garbage.yaml",
            "garbage_json": tmp / "garbage.json", "wrong_schema": tmp / "schema.json", "non_utf8": tmp / "binary.yaml",
            "directory": tmp / "adir", "through_a_file": tmp / "afile" / "x.yaml"}


def _argv(path: list[str], cmd: Any, tmp: Path, bad_param: str | None, bad: str | None) -> list[str]:
    argv = list(path)
    for p in cmd.params:
        is_opt = p.param_type_name == "option"
        value: str | None = None
        if p.name == bad_param:
            value = bad
        elif p.required:
            value = REQUIRED.get(p.name, "1").format(tmp=tmp)
        elif p.name == "connect":
            value = CONNECT
        if value is None:
            continue
        argv += [p.opts[0], value] if is_opt else [value]
    return argv


class _Hung(BaseException):  # not an Exception: a command's own handlers must not swallow it
    pass


def run(argv: list[str]) -> tuple[int, str, str]:
    """`esther ARGV` in this process through the console entry point: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    old = sys.argv
    sys.argv = ["esther", *argv]

    def hung(*_: Any) -> None:
        raise _Hung(f"esther {' '.join(argv)} ran for over {TIME_LIMIT_S} s")

    prev = signal.signal(signal.SIGALRM, hung)
    signal.alarm(TIME_LIMIT_S)
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            cli.main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, prev)
        sys.argv = old
    return code, out.getvalue(), err.getvalue()


def _check(argv: list[str]) -> None:
    code, out, err = run(argv)
    assert code != 0, f"esther {' '.join(argv)} exited 0:\n{out}{err}"
    assert "Traceback" not in out + err, f"esther {' '.join(argv)} printed a traceback:\n{err}"
    lines = [ln for ln in (out + err).splitlines() if ln.strip() and not ln.startswith("{")]  # JSON logs aside
    said = [ln for ln in lines if "error" in ln.lower() or ln.startswith("FAIL")]  # doctor reports its checks
    assert said, f"esther {' '.join(argv)}: no error message:\n{out}{err}"


def _file_cases() -> list[Any]:
    cases = []
    for path, cmd in COMMANDS:
        for p in cmd.params:
            if p.name in READS:
                kinds = ["missing", "empty", "garbage_yaml", "garbage_json", "wrong_schema", "non_utf8", "directory",
                         "through_a_file"]
                if path[0] in ("service", "router"):
                    kinds.remove("empty")  # no settings at all: the defaults, a valid run
                cases += [pytest.param(path, p.name, kind, id=f"{' '.join(path)}-{p.name}-{kind}") for kind in kinds]
            elif p.name in WRITES and path[0] not in ("bench", "sim"):  # those write after a long run
                cases.append(pytest.param(path, p.name, "through_a_file", id=f"{' '.join(path)}-{p.name}-unwritable"))
    return cases


@pytest.mark.parametrize(("path", "param", "kind"), _file_cases())
def test_bad_files(path: list[str], param: str, kind: str, tmp_path: Path) -> None:
    cmd = {tuple(p): c for p, c in COMMANDS}[tuple(path)]
    bad = bad_files(tmp_path)[kind]
    _check(_argv(path, cmd, tmp_path, param, str(bad)))


@pytest.mark.parametrize("path", [pytest.param(p, id=" ".join(p)) for p, _ in COMMANDS])
def test_bad_arguments(path: list[str], tmp_path: Path) -> None:
    cmd = {tuple(p): c for p, c in COMMANDS}[tuple(path)]
    _check([*path, "--no-such-option"])
    for p in cmd.params:  # a number where a number is due, given a word
        if p.param_type_name == "option" and p.name not in READS | WRITES and "float" in repr(p.bare_type) + repr(
                getattr(p, "type_descriptor", "")):
            _check(_argv(path, cmd, tmp_path, p.name, "not-a-number"))
