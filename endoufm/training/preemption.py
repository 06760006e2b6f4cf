"""Stopping a run on a signal, owned here: ``StopRequest`` and the DataLoader workers' signal handling.

SIGTERM (a cluster's preemption: SLURM and the like send it, then SIGKILL after a grace period) and SIGINT
(Ctrl-C) only set a flag; the Trainer reads it between steps, finishes the step in flight, saves
``weights_last`` at that step and stops with ``errors.Interrupted`` (docs/training.md, "Preemption"). A second
signal exits at once (``os._exit``, code 128 + the signal): that corrupts nothing, since every file of a run is
written under a temporary name and renamed into place (``io.atomic``), so what is on disk is the last
complete save. DataLoader workers ignore both signals (``ignore_stop_signals``): a Ctrl-C reaches the whole
process group, and a worker that died of it would fail the main process's next batch before it could save.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any, Dict, Optional

__all__ = ["STOP_SIGNALS", "StopRequest", "ignore_stop_signals", "signal_name"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def signal_name(signum: int) -> str:
    """``SIGTERM``, ``SIGINT``, ..."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class StopRequest:
    """The stop flag of one training process: ``install()`` routes SIGTERM and SIGINT to it (main thread only),
    ``restore()`` puts the previous handlers back. ``signum`` is the first signal received (None: none)."""

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self._previous: Dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal_name(self.signum) if self.signum is not None else ""

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum or 0)

    def request(self, signum: int) -> None:
        """Stop as if ``signum`` had arrived (another DDP rank's signal); a first request is kept."""
        if self.signum is None:
            self.signum = int(signum)

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():  # signal.signal works there only
            return
        for s in STOP_SIGNALS:
            self._previous[s] = signal.signal(s, self._handle)

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
            return
        sys.stderr.write(f"second {signal_name(signum)}: exiting at once; every file already written is complete "
                         "(weights_last is the last completed save)\n")
        sys.stderr.flush()
        os._exit(128 + signum)


def ignore_stop_signals(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: workers ignore SIGTERM and SIGINT; the main process stops them."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
