"""What the options say about this process: its torch CPU threads and its device.

torch is imported inside the two functions: the options package stays torch-free so that every ``--help``
returns at once.
"""

from __future__ import annotations

import argparse

__all__ = ["apply_num_threads", "resolve_device"]


def apply_num_threads(opts: argparse.Namespace) -> None:
    """``--num_threads N`` (N > 0): torch's intra-op CPU threads for this process."""
    if int(getattr(opts, "num_threads", 0) or 0) > 0:
        import torch  # lazy: keeps --help torch-free

        torch.set_num_threads(int(opts.num_threads))


def resolve_device(opts: argparse.Namespace):
    import torch  # lazy: keeps --help torch-free

    if opts.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(opts.device)
