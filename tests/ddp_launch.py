"""Run a command under ``torchrun`` in the tests: a free port each try, the child's stderr in the failure."""

from __future__ import annotations

import socket
import subprocess
import sys
from typing import List, Sequence

# torchrun's store could not listen on the port it was given: another process took the free port between the
# test choosing it and torchrun binding it (the only failure that is retried)
PORT_TAKEN = ("EADDRINUSE", "address already in use", "Address already in use")


def free_port() -> str:
    """A port no process listens on now (the OS picks it; a fixed one collides with another run of a test)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return str(sock.getsockname()[1])


def torchrun_prefix(nproc: int, port: str) -> List[str]:
    """``python -m torch.distributed.run`` with ``nproc`` processes on this machine at ``port``."""
    return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc),
            "--master_addr", "127.0.0.1", "--master_port", port]


def port_taken(stderr: str) -> bool:
    """Whether torchrun failed because its port was taken (see PORT_TAKEN)."""
    return any(s in stderr for s in PORT_TAKEN)


def run_torchrun(nproc: int, args: Sequence[str], tries: int = 3, **kwargs) -> subprocess.CompletedProcess:
    """``torchrun`` of ``args`` (the script and its options), text output captured.

    Retried with another port only when the port was taken; any other failure is returned as it is, so the
    caller's assertion shows the child's stderr.
    """
    for _ in range(tries):
        result = subprocess.run([*torchrun_prefix(nproc, free_port()), *args], capture_output=True, text=True,
                                **kwargs)
        if result.returncode == 0 or not port_taken(result.stderr):
            return result
    return result
