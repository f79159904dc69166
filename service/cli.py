"""`tolfarm` command line: one sub-command module per concern, registered here.

Each module in COMMANDS exposes `register(subparsers)`, which adds its sub-command(s) and sets
`func` on the parser; `func(args)` returns the process exit code. Errors a user can fix are raised
as `CliError` and printed as one line, exit code 2 (no traceback).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

COMMANDS = (
    "service.cli_render",  # tolfarm render: local, in-process pilot + final (no Redis)
    "service.cli_farm",  # tolfarm serve / worker / up: the render farm
    "service.client.commands",  # tolfarm submit / jobs / status / cancel / fetch: a farm's REST API
)


class CliError(Exception):
    """A problem with the user's input or environment, reported in one line."""


def pydantic_message(error: dict) -> str:
    """A pydantic error's message without the "Value error, " its validators' ValueErrors get."""
    return error["msg"].removeprefix("Value error, ")


def duration(seconds: float) -> str:
    """A duration for a person to read, to about two significant digits: a job or a render stage
    shorter than 0.05 s read '0.0 s' at one decimal ('done in 0.0 s'), so below a second it is
    in milliseconds ('38 ms', '4.2 ms', '0.31 ms')."""
    if seconds >= 0.9995:
        return f"{seconds:.1f} s"
    ms = seconds * 1e3
    return f"{ms:.{0 if ms >= 9.95 else 1 if ms >= 0.995 else 2}f} ms"


def warn(text: str) -> None:
    """A warning about the user's input, on stderr with the other messages: on stdout it went
    down a pipe meant for the command's result, and a reader gone (`| head -0`) stopped the
    render before it wrote its image."""
    print(f"warning: {text}", file=sys.stderr, flush=True)


def announce(text: str) -> None:
    """A server's informational line on stdout. A reader that has gone (`tolfarm up | head -1`)
    is no reason to stop serving: the API died of the BrokenPipeError, and `up` then stopped the
    whole farm. Later lines go to /dev/null (a bad-input sweep, session 34)."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        _stdout_to_devnull()


def _stdout_to_devnull() -> None:
    """Send stdout to /dev/null: its reader has gone, and what is still buffered (and flushed at
    exit) would meet the same BrokenPipeError."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def path_argument(text: str) -> Path:
    """A path flag's value: Path("") is ".", so an empty -o (an unset shell variable, -o "$OUT")
    was refused as '-o must end in .exr or .png, got .' and an empty scene as 'scene file . is a
    directory' (a walk through README, session 35)."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path")
    return Path(text)


def make_folder(folder: Path, flag: str = "-o") -> None:
    """Make `folder` and its parents, writable, or a CliError saying why not (before any work
    whose outputs go there is done)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        # the file in the way named: 'cannot create folder out/maps: Not a directory' left the
        # user to find that out was a file (a walk through README, session 35)
        for p in reversed((folder, *folder.parents)):
            if p.is_symlink() and not p.exists():
                raise CliError(f"{flag}: cannot create folder {folder}: {p} is a link to {os.readlink(p)}, "
                               "which does not exist") from None
            if p.exists() and not p.is_dir():
                raise CliError(f"{flag}: cannot create folder {folder}: {p} is a file") from None
        raise CliError(f"{flag}: cannot create folder {folder}: {exc.strerror or exc}") from None
    except OSError as exc:
        raise CliError(f"{flag}: cannot create folder {exc.filename or folder}: {exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CliError(f"{flag}: folder {folder} is not writable")


def clear_rate_maps(maps: Path) -> None:
    """Remove the rate maps r1.png, r2.png, ... a render into the same folder left in `maps`: a job
    of fewer levels writes fewer, and an old r2.png beside a new r1.png reads as this job's."""
    for path in maps.glob("r*.png"):
        if path.stem[1:].isdigit():
            try:
                path.unlink()
            except OSError as exc:
                raise CliError(f"cannot remove the old rate map {path}: {exc.strerror or exc}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tolfarm", description="Render a scene to a requested error.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that part of the CLI is not installed yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that has gone is met here, not in the interpreter's exit
        return code
    except BrokenPipeError:
        # `tolfarm status ID --json | head -3`: the reader took what it wanted and went; a
        # traceback was printed (a walk through README, session 35). 141 is what a shell reports
        # for a program SIGPIPE stopped, as `git log | head` is
        _stdout_to_devnull()
        return 141
    except CliError as exc:
        print(f"tolfarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tolfarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # run as `python -m service.cli`, this file is `__main__`, a second copy of the module whose
    # CliError is not the one the sub-command modules raise: hand over to the imported one
    from service.cli import main as _main
    sys.exit(_main())
