"""Each experiment of the registry as command lines: its ``train.py`` command and the evaluations its tables
need (argument lists with the shell variables ``$SCARED``, ``$HAMLYN``, ``$CKPT``, ``$SEED``, ``$W`` unexpanded).

Derived from the registry, not stored in it: ``docs/experiments.md`` prints these commands (``render``), and the
tests parse them with the project's option parsers.
"""

from __future__ import annotations

from typing import List

from .registry import CKPT_ARGS, DATA_VARS, EVALUATIONS, Experiment, experiment_evaluations

__all__ = ["run_name", "train_command", "evaluation_commands"]


def run_name(exp: Experiment, seed_var: str = "$SEED") -> str:
    """The run folder name of ``exp`` for one seed: ``<name>_seed<k>``."""
    return f"{exp.name}_seed{seed_var}"


def train_command(exp: Experiment, seed: str = "$SEED", log_dir: str = "runs") -> List[str]:
    """The train.py argument list of ``exp`` (shell variables $SCARED/$HAMLYN/$CKPT/$SEED unexpanded)."""
    if not exp.trains:
        raise ValueError(f"experiment {exp.name} is evaluation-only")
    args = ["python", "train.py"]
    for cfg in exp.configs:
        args += ["--config", cfg]
    args += ["--data_path", DATA_VARS[exp.dataset]]
    for opt in exp.checkpoints:
        args += [f"--{opt}", CKPT_ARGS[opt]]
    args += list(exp.extra_args)
    args += ["--log_dir", log_dir, "--model_name", run_name(exp, seed), "--seed", seed]
    return args


def evaluation_commands(exp: Experiment, seed: str = "$SEED", log_dir: str = "runs") -> List[List[str]]:
    """One argument list per evaluation the tables need for ``exp`` (depth, pose, parameter count)."""
    run = f"{log_dir}/{run_name(exp, seed) if exp.trains else exp.name}"
    cmds = []
    for stem in experiment_evaluations(exp.name):
        out = f"{run}/eval/{stem}.json"
        if stem == "params":
            cmd = ["python", "scripts/count_params.py"]
            for cfg in exp.configs:
                cmd += ["--config", cfg]
            cmds.append(cmd + ["--output_json", out])
            continue
        ev = EVALUATIONS[stem]
        source = ["--load_weights_folder", "$W"] if exp.trains else list(exp.eval_args)
        cmds.append(["python", ev.script] + source + list(ev.args) + ["--output_json", out])
    return cmds

