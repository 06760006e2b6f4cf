"""``run_cli(main)``: every command-line script's entry point.

Expected errors (``endoufm.errors.EndoUFMError`` and the package's typed errors derived from it) print one
``error: <message>`` line on stderr and exit with code 1, as argparse does for a bad option. ``--debug`` on
the command line (removed before ``main`` sees it) or ``ENDOUFM_DEBUG=1`` shows the full traceback instead.
Unexpected exceptions keep their traceback.

No torch import here: the scripts parse their options before importing heavy modules.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Callable, List, Optional, Sequence

from .errors import EndoUFMError, Interrupted

__all__ = ["run_cli", "debug_enabled"]


def debug_enabled(argv: Optional[Sequence[str]] = None) -> bool:
    argv = sys.argv[1:] if argv is None else argv
    return "--debug" in argv or os.environ.get("ENDOUFM_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


def _error_line(line: str) -> None:
    """One line to stderr in one write: DDP ranks share the stream, and ``print`` writes text and newline
    separately (two ranks' lines ran together without this)."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def run_cli(main: Callable[..., Any], argv: Optional[Sequence[str]] = None) -> None:
    """Run ``main(argv)`` and exit: its return code (``None`` = 0), 1 after an expected error, 130 on Ctrl-C,
    ``Interrupted.exit_code`` after training stopped on a signal with its state saved."""
    args: List[str] = list(sys.argv[1:] if argv is None else argv)
    debug = debug_enabled(args)
    args = [a for a in args if a != "--debug"]
    if debug:
        os.environ["ENDOUFM_DEBUG"] = "1"
    try:
        code = main(args)
    except Interrupted as exc:  # a stop on a signal, state saved: its one line, the signal's exit code
        if debug:
            raise
        _error_line(str(exc))
        sys.exit(exc.exit_code)
    except EndoUFMError as exc:
        if debug:
            raise
        message = str(exc).strip() or type(exc).__name__
        if "Original Traceback" in message:  # re-raised from a DataLoader worker: keep the worker's message
            message = message.rsplit(f"{type(exc).__name__}: ", 1)[-1].strip()
        _error_line(f"error: {message}")
        sys.exit(1)
    except KeyboardInterrupt:
        if debug:
            raise
        _error_line("error: interrupted")
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)
