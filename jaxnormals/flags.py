"""Argument types shared by ``jaxnormals``, ``train.py`` and ``evaluate.py``: one syntax.

Lists are comma-separated (``--scales 0.03,0.04``), models are run folders or ``default``
(the shipped weights), and every value is checked when the command line is parsed, before
any work. Importing this module does not import JAX.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from importlib import metadata

__all__ = ["add_distributed", "add_distributed_value", "add_version", "check_distributed",
           "column_names", "comma_list", "distributed_value", "finite_float",
           "non_negative_int", "positive_float", "positive_int", "version", "viewpoint"]


def version() -> str:
    """The installed distribution's version (importlib.metadata), else the package's."""
    try:
        return metadata.version("jaxnormals")
    except metadata.PackageNotFoundError:
        from jaxnormals import __version__

        return __version__


def add_version(parser: argparse.ArgumentParser) -> None:
    """Adds ``--version`` (prints ``jaxnormals X.Y.Z`` and exits)."""
    parser.add_argument("--version", action="version", version=f"jaxnormals {version()}")


def add_distributed(parser: argparse.ArgumentParser, *, work: str) -> None:
    """Adds ``--distributed`` and its three options (see `jaxnormals.distributed.initialize`).

    Args:
      parser: the parser (or sub-parser) to extend.
      work: what the processes share, for the help text (e.g. "the clouds").
    """
    parser.add_argument(
        "--distributed", action="store_true",
        help=f"join a multi-process run (jax.distributed.initialize) and share {work} "
             f"over its processes; start the same command in every process. Without the "
             f"three options below they come from JAX_COORDINATOR_ADDRESS, "
             f"JAX_NUM_PROCESSES and JAX_PROCESS_ID, else JAX detects the cluster (SLURM, "
             f"Open MPI, ...)")
    parser.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                        help="with --distributed: the address of process 0")
    parser.add_argument("--num-processes", type=positive_int, default=None, metavar="P",
                        help="with --distributed: the number of processes")
    parser.add_argument("--process-id", type=non_negative_int, default=None, metavar="I",
                        help="with --distributed: this process's index, 0 to P-1")


def distributed_value(text: str) -> tuple[str | None, int | None, int | None]:
    """``auto`` or ``HOST:PORT,P,I`` -> (coordinator, processes, process id); auto: (None,
    None, None), from the environment or the cluster."""
    if text.strip().lower() == "auto":
        return None, None, None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3 or ":" not in parts[0]:
        raise argparse.ArgumentTypeError(f"expected auto or HOST:PORT,P,I (the coordinator, "
                                         f"the number of processes, this process's index), "
                                         f"got {text!r}")
    processes = positive_int(parts[1])
    index = non_negative_int(parts[2])
    if index >= processes:
        raise argparse.ArgumentTypeError(f"the process index {index} must be below the number "
                                         f"of processes {processes}")
    return parts[0], processes, index


def add_distributed_value(parser: argparse.ArgumentParser, *, work: str) -> None:
    """Adds ``--distributed [auto | HOST:PORT,P,I]``: one option for the multi-process run
    (see `jaxnormals.distributed.initialize`); ``args.distributed`` is None or
    `distributed_value`'s triple."""
    parser.add_argument(
        "--distributed", nargs="?", const=(None, None, None), default=None,
        type=distributed_value, metavar="HOST:PORT,P,I",
        help=f"share {work} over the processes of a run: process 0's address, their "
             f"number, this one's index (alone: from JAX_* variables or the cluster)")


def check_distributed(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuses --coordinator/--num-processes/--process-id without --distributed, and a
    process id outside [0, --num-processes) (argparse's usage error, exit status 2)."""
    given = [f for f in ("coordinator", "num_processes", "process_id")
             if getattr(args, f) is not None]
    if given and not args.distributed:
        parser.error(f"--{given[0].replace('_', '-')} needs --distributed")
    if (args.process_id is not None and args.num_processes is not None
            and args.process_id >= args.num_processes):
        parser.error(f"--process-id {args.process_id} must be below --num-processes "
                     f"{args.num_processes}")


def _integer(text: str, minimum: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = minimum - 1
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _integer(text, 1, "a positive integer")


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return _integer(text, 0, "a non-negative integer")


def finite_float(text: str) -> float:
    """A finite number."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def comma_list(item: Callable[[str], object], *, length: int | None = None,
               what: str = "values") -> Callable[[str], tuple]:
    """An argparse type for ``a,b,c`` (spaces allowed around items), each parsed by `item`.

    Args:
      item: the type of one item (raises argparse.ArgumentTypeError or ValueError).
      length: the number of items required, or None for one or more.
      what: how to name the items in messages.
    """
    def parse(text: str) -> tuple:
        parts = [p.strip() for p in text.split(",")]
        if not any(parts) or (length is None and "" in parts):
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}")
        if length is not None and len(parts) != length:
            raise argparse.ArgumentTypeError(f"expected {length} comma-separated {what}, "
                                             f"got {text!r}")
        try:
            return tuple(item(p) for p in parts)
        except (argparse.ArgumentTypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(f"in {text!r}: {exc}") from None

    parse.__name__ = f"comma-separated {what}"
    return parse


def _name(text: str) -> str:
    if not text or any(c.isspace() for c in text):
        raise argparse.ArgumentTypeError(f"bad column name {text!r}")
    return text


viewpoint = comma_list(finite_float, length=3, what="numbers x,y,z")
column_names = comma_list(_name, what="column names")
