"""Command line: ``sim <command>`` (also ``python -m sim``).

One module per command (``sim/cli/<command>.py``), each a thin shell around library calls
with an ``add_parser(subparsers)`` that registers it; :data:`COMMANDS` lists them in the order
``sim --help`` shows. Only the module of the command that runs is imported (the others bring
the campaign, TRN and gallery code); ``sim --help`` and a mistyped command import them all.
Exit codes: 0 success, 2 bad input (the error on stderr names the key or file), 1 internal
failure, 130 interrupted.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
import traceback
import warnings

import sim
from sim.campaign import CampaignError
from sim.flight.trajectory import TrajectoryError
from sim.output.dataset import DatasetError
from sim.scene import SceneError
from sim.terrain.dem import TerrainError

__all__ = ["main", "console_main", "build_parser", "COMMANDS", "USER_ERRORS"]

#: The commands (modules ``sim.cli.<name>``), in ``sim --help`` order.
COMMANDS = ("run", "schema", "inspect", "linkbudget", "render", "view", "gallery", "trn", "campaign", "bench",
            "compile")

#: Errors caused by the input (scene, files, campaign, dataset): exit 2 with the message.
USER_ERRORS = (SceneError, TerrainError, TrajectoryError, DatasetError, CampaignError)


def build_parser(commands: tuple[str, ...] = COMMANDS) -> argparse.ArgumentParser:
    """The ``sim`` argument parser with the sub-commands ``commands`` (default all; each one's
    module is imported here)."""
    p = argparse.ArgumentParser(prog="sim", description="Physics-based lidar simulator for lunar Active TRN")
    p.add_argument("--version", action="version", version=f"{sim.SIMULATOR_NAME} {sim.__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for name in commands:
        importlib.import_module(f"sim.cli.{name}").add_parser(sub)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (implausible relief, a run with no hit...) as one ``warning: ...`` line on stderr."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser((argv[0],) if argv and argv[0] in COMMANDS else COMMANDS)
    args = parser.parse_args(argv)
    previous, warnings.showwarning = warnings.showwarning, _show_warning
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `sim ... | head`: the reader stopped; no traceback (Python docs' recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception:  # noqa: BLE001 - internal failure: show it, exit 1
        traceback.print_exc()
        print("internal error (please report it with the scene file)", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = previous


def console_main() -> None:
    """The ``sim`` program (console script and ``python -m sim``): :func:`main`, then exit.

    Before the interpreter shuts down, every object is frozen out of the garbage collector:
    its last collections would otherwise walk the whole heap of the imported libraries (numba's
    type registries, scipy, rerun...) a few times, about 0.8 CPU-s after the run has finished.
    Nothing is left to finalise by then (the outputs are written, closed and renamed; the
    standard streams are flushed by the interpreter as usual).
    """
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    console_main()
