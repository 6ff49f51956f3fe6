"""The `rig` command: one entry point, thin subcommands (parse, call, print).

Data goes to stdout, messages and progress to stderr. Exit status: 0 ok, 1 the work failed,
2 bad input. ``--debug`` (anywhere on the line) shows tracebacks.
"""

from __future__ import annotations

import os
import sys
import traceback

import typer

from dataset.errors import GripforceError
from rig.cli import _common, _help
from rig.cli import calibrate as _calibrate
from rig.cli import dataset as _dataset
from rig.cli import demo as _demo
from rig.cli import flash as _flash
from rig.cli import hw as _hw
from rig.cli import live as _live
from rig.cli import models as _models
from rig.cli import record as _record
from rig.cli import simulate_session as _simulate_session

# libav, inside OpenCV, prints its own lines ("moov atom not found") before the one-line error
# about a bad video; quiet unless --debug (OpenCV reads this once, when it opens its first video).
if "--debug" not in sys.argv:
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

app = typer.Typer(
    name="rig",
    help="gripforce: record grip force on the bench rig, build datasets, train and evaluate "
    "video force estimators. Run `rig demo` to see the whole pipeline on the virtual rig.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
) -> None:
    _common.STATE.debug = debug


for _module in (
    _hw, _simulate_session, _record, _calibrate, _dataset, _models, _flash, _demo, _live
):
    _module.register(app)

# after every command is registered: docstring paragraphs become one line each, so rich
# wraps them at the terminal's width instead of keeping the source's line breaks
_help.reflow_app(app)


def run(argv: list[str] | None = None) -> int:
    """Run ``rig`` with ``argv`` (default: ``sys.argv[1:]``) and return the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    try:
        app(args=args, prog_name="rig", standalone_mode=True)
    except SystemExit as exc:
        code = exc.code
        if code is None:
            return 0
        return code if isinstance(code, int) else 1
    except GripforceError as exc:
        if debug:
            traceback.print_exc()
        _common.err(f"error: {exc}")
        return exc.exit_code
    except KeyboardInterrupt:
        _common.err("interrupted")
        return 130
    return 0


def main() -> None:
    sys.exit(run())
