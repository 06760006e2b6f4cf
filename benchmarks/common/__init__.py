"""Code the benchmarks share (``benchmarks/*.py`` and ``tests/``), outside the package ``endoufm``.

- ``inputs``: seeded random training batches and the perturbation of all-zero parameters;
- ``timing``: timers, memory, medians and ratios, the machine description;
- ``flops``: FLOPs of a call and of a training step (meta device);
- ``steps``: the training-step benchmark's child processes and the comparison of their first steps.

Imported as ``benchmarks.common.<module>`` with the repository root on ``sys.path`` (the benchmark scripts
put it there, as the scripts in ``scripts/`` do; the tests through ``tests/conftest.py``). ``benchmarks`` is a
namespace package (no ``__init__.py``: the folder holds the scripts).

Units: seconds, MiB (``*_mb`` = 2^20 bytes), FLOPs counted as 2 per multiply-add (FlopCounterMode's rule).
"""
