"""The paper's experiments: the registry of its tables and runs (``registry``), their commands
(``commands``), results read back from run folders (``collect``), the tables and ``docs/experiments.md``
rendered (``render``, text blocks in ``templates/``), the Discussion's scale-robustness study
(``scale_robustness``) and the command lines of both scripts (``cli``). See docs/experiments.md."""
