"""Training: the ``Trainer`` (``trainer``), one training step as the benchmarks run it (``step``), model
selection on the val split (``selection``), the run-folder layout (``run_folder``) and the data order
(``sampling``). See docs/training.md."""
