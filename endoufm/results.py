"""The paper's experiments as data, and evaluation JSONs turned back into the paper's tables.

Three parts:

1. **The registry** (``EXPERIMENTS``, ``PAPER_TABLES``): one ``Experiment`` per training run (a base config
   plus an optional overlay in ``configs/ablations/``, the pretrained checkpoints it is given, extra options)
   or evaluation-only baseline, and one ``PaperTable`` per table of the paper (Tables II–XIII of
   ``EndoUFM.tex``; Table I only defines the metrics) whose rows carry the paper's numbers and name the run
   and the evaluation file that reproduce them. ``docs/experiments.md`` is rendered from it
   (``render_experiments_doc``), so the commands and the paper's numbers cannot drift apart.
2. **Collection** (``find_runs``, ``group_runs``, ``aggregate``): a run folder ``<log_dir>/<model_name>/``
   holds ``eval/<stem>.json`` files written by the evaluation scripts, named by what they measured:
   ``depth_<dataset>.json`` (``evaluate_depth.py --output_json``: abs_rel … a3, abs_diff, num_images,
   ratio_median, ratio_std), ``pose_<sequence>.json`` (``evaluate_pose.py --output_json``: ate_mean, ate_std,
   re_mean, re_std, …) and ``params.json`` (``scripts/count_params.py --output_json``). Runs that repeat with
   other seeds are grouped (``<name>_seed<k>`` by default, or identical ``opts.json`` apart from the seed and
   the bookkeeping options) and reported as mean ± sample std (ddof 1) over the seeds.
3. **Rendering** (``render_table``): the paper's table layout in Markdown or LaTeX: per row our mean ± std
   (and the number of runs) followed by the paper's row; the best of our rows and the best of the paper's rows
   in bold per column (compared at the displayed precision, ties all bold).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import re
import shlex
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from .errors import EndoUFMError
from .io.atomic import atomic_write
from .options import GROUPING_IGNORES
from .training.run_folder import best_weights_folder

__all__ = [
    "Column",
    "Row",
    "PaperTable",
    "Experiment",
    "Evaluation",
    "DEPTH_COLUMNS",
    "EVALUATIONS",
    "EXPERIMENTS",
    "PAPER_TABLES",
    "SEEDS",
    "ResultsError",
    "RunResults",
    "load_result_json",
    "find_runs",
    "group_runs",
    "aggregate",
    "render_table",
    "render_runs_table",
    "train_command",
    "evaluation_commands",
    "render_experiments_doc",
    "main",
]


class ResultsError(EndoUFMError, ValueError):
    """A result file or run folder is not what the collection expects (the message names it)."""


# ==================================================================================================
# registry: columns, rows, tables, experiments
# ==================================================================================================


@dataclass(frozen=True)
class Column:
    """One metric column. ``key`` is a key of the result JSON (dotted for nested: ``depth.total``);
    ``source`` overrides the row's result file stem (the pose table takes one file per column)."""

    key: str
    header: str
    lower_is_better: bool
    decimals: int = 3
    source: Optional[str] = None
    scale: float = 1.0
    bold: bool = True  # mark the best value (the paper does not for parameter counts)


DEPTH_COLUMNS: Tuple[Column, ...] = (
    Column("abs_rel", "Abs Rel ↓", True),
    Column("sq_rel", "Sq Rel ↓", True),
    Column("rmse", "RMSE ↓", True),
    Column("rmse_log", "RMSE log ↓", True),
    Column("a1", "δ1 ↑", False),
    Column("a2", "δ2 ↑", False),
    Column("a3", "δ3 ↑", False),
)
PARAM_COLUMNS: Tuple[Column, ...] = (
    Column("depth.total", "Total (M)", True, decimals=2, source="params", scale=1e-6, bold=False),
    Column("depth.trainable", "Train. (M)", True, decimals=2, source="params", scale=1e-6, bold=False),
)
POSE_COLUMNS: Tuple[Column, ...] = (
    Column("ate_mean", "ATE (Seq 1) ↓", True, decimals=4, source="pose_sequence1"),
    Column("ate_mean", "ATE (Seq 2) ↓", True, decimals=4, source="pose_sequence2"),
    Column("ate_mean", "ATE (Seq 3) ↓", True, decimals=4, source="pose_sequence3"),
)

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
POSE_KEYS = ("ate_mean", "ate_std", "re_mean", "re_std", "num_snippets")


@dataclass(frozen=True)
class Row:
    """A row of a paper table: ``label`` as the paper prints it, ``paper`` its numbers (by column key;
    None where the paper has '-'), ``run`` the experiment that reproduces it (None: another method's
    code, not reproducible here) and ``result`` the evaluation file stem it is read from."""

    label: str
    paper: Tuple[Optional[float], ...]
    run: Optional[str] = None
    result: str = "depth_scared"


@dataclass(frozen=True)
class PaperTable:
    key: str
    number: str  # the paper's Roman numeral (order of the tables in EndoUFM.tex)
    label: str  # the LaTeX \label
    title: str
    columns: Tuple[Column, ...]
    rows: Tuple[Row, ...]
    label_header: str = "Method"
    notes: str = ""


@dataclass(frozen=True)
class Evaluation:
    """How to produce ``eval/<stem>.json`` for a run: the script and its dataset arguments."""

    stem: str
    script: str
    args: Tuple[str, ...]


CKPT_ARGS: Dict[str, str] = {
    "depth_anything_ckpt": "$CKPT/depth_anything_vitb14.pth",
    "medsam_ckpt": "$CKPT/medsam_vit_b.pth",
    "pose_ckpt": "$CKPT/resnet18-f37072fd.pth",
}
ALL_CKPTS: Tuple[str, ...] = tuple(CKPT_ARGS)
DATA_VARS = {"scared": "$SCARED", "hamlyn": "$HAMLYN", "servct": "$SERVCT", "endonerf": "$ENDONERF"}
BASE_CONFIGS = {"scared": "configs/endoufm_scared.yaml", "hamlyn": "configs/endoufm_hamlyn.yaml"}
SEEDS: Tuple[int, ...] = (314, 315, 316)

# The paper (and the authors' code) evaluates every dataset with depth capped at 150 mm and a minimum of 1e-3;
# the project's defaults for SERV-CT / Hamlyn follow AF-SfMLearner (1-180 / 1-150). The zero-shot commands
# pass the paper's range explicitly.
PAPER_RANGE = ("--eval_min_depth", "0.001", "--eval_max_depth", "150")

EVALUATIONS: Dict[str, Evaluation] = {
    "depth_scared": Evaluation("depth_scared", "evaluate_depth.py",
                               ("--dataset", "scared", "--data_path", "$SCARED", "--eval_split", "endovis")),
    "depth_hamlyn": Evaluation("depth_hamlyn", "evaluate_depth.py",
                               ("--dataset", "hamlyn", "--data_path", "$HAMLYN", "--eval_split", "hamlyn")),
    "depth_servct": Evaluation("depth_servct", "evaluate_depth.py",
                               ("--dataset", "servct", "--data_path", "$SERVCT", "--eval_split", "all")
                               + PAPER_RANGE),
    "depth_endonerf": Evaluation("depth_endonerf", "evaluate_depth.py",
                                 ("--dataset", "endonerf", "--data_path", "$ENDONERF", "--eval_split", "all")
                                 + PAPER_RANGE),
    "pose_sequence1": Evaluation("pose_sequence1", "evaluate_pose.py",
                                 ("--data_path", "$SCARED", "--eval_split", "sequence1")),
    "pose_sequence2": Evaluation("pose_sequence2", "evaluate_pose.py",
                                 ("--data_path", "$SCARED", "--eval_split", "sequence2")),
}


@dataclass(frozen=True)
class Experiment:
    """A run of the paper's experiments.

    ``overlay``: a file in ``configs/ablations/`` applied after ``base`` (None: the base config itself).
    ``checkpoints``: the pretrained-checkpoint options the train command passes (leaving one out = that
    foundation model is *not pretrained*, random weights). ``extra_args``: further train options that are
    paths (not configurable in a shared YAML, e.g. ``--mask_dir``). ``trains=False``: evaluation only
    (``eval_args`` replaces ``--load_weights_folder``).
    """

    name: str
    summary: str
    dataset: str = "scared"
    overlay: Optional[str] = None
    checkpoints: Tuple[str, ...] = ALL_CKPTS
    extra_args: Tuple[str, ...] = ()
    trains: bool = True
    eval_args: Tuple[str, ...] = ()
    prepare: Tuple[str, ...] = ()  # shell lines to run once before training (e.g. degraded masks)
    notes: str = ""

    @property
    def base(self) -> str:
        return BASE_CONFIGS[self.dataset]

    @property
    def configs(self) -> Tuple[str, ...]:
        return (self.base,) if self.overlay is None else (self.base, self.overlay)


def _abl(name: str) -> str:
    return f"configs/ablations/{name}.yaml"


NO_SAM_NOTE = ("The paper's 'SegmentAnything ✗' rows most likely use IID-SfMLearner's ResNet decomposition "
               "network; this architecture has no such option, so 'no SAM' is approximated by the same SAM "
               "ViT-B with random weights (no --medsam_ckpt), no adapter, and the whole decomposition decoder "
               "trained (decomp_decoder_train: all) so that the decomposition can still be learned.")

EXPERIMENTS: Dict[str, Experiment] = {e.name: e for e in (
    Experiment("endoufm_scared", "EndoUFM, the paper's SCARED configuration (the final model of every table)"),
    Experiment("endoufm_hamlyn", "EndoUFM, the paper's Hamlyn configuration", dataset="hamlyn"),
    Experiment("depth_anything_zeroshot", "Depth Anything V1 ViT-B as released, no training (zero-shot baseline, "
               "relative inverse depth, median scaling)", trains=False,
               eval_args=("--baseline", "depth_anything", "--depth_anything_ckpt", CKPT_ARGS["depth_anything_ckpt"])),
    # Table VI: module ablation
    Experiment("da_frozen_no_sam", "Depth Anything pretrained and frozen (no adapter, no Res-DSC; the four heads "
               "train), no MedSAM, no L_mes", overlay=_abl("da_frozen_no_sam"),
               checkpoints=("depth_anything_ckpt", "pose_ckpt"), notes=NO_SAM_NOTE),
    Experiment("da_rvlora_no_sam", "Depth Anything + RVLoRA (no Res-DSC), no MedSAM, no L_mes",
               overlay=_abl("da_rvlora_no_sam"), checkpoints=("depth_anything_ckpt", "pose_ckpt"),
               notes=NO_SAM_NOTE),
    Experiment("da_full_no_sam", "Depth Anything + RVLoRA + Res-DSC, no MedSAM, no L_mes",
               overlay=_abl("da_full_no_sam"), checkpoints=("depth_anything_ckpt", "pose_ckpt"), notes=NO_SAM_NOTE),
    Experiment("sam_frozen", "+ MedSAM pretrained, not adapted (no RVLoRA in the SAM encoder), no L_mes",
               overlay=_abl("sam_frozen")),
    Experiment("no_mes", "+ MedSAM with RVLoRA, without L_mes (λ_mes = 0; no masks needed)", overlay=_abl("no_mes")),
    Experiment("sam_res_dsc", "+ Res-DSC in the SAM branch too, no L_mes", overlay=_abl("sam_res_dsc"),
               notes="The paper does not say where the SAM-branch Res-DSC blocks go; this entry mirrors the depth "
                     "branch (after SAM blocks 2, 5, 8, 11). Blocks 0-8 of SAM are frozen, so the block-2 module "
                     "puts the autograd graph back into blocks 3-8 (slower, more memory than the final model)."),
    # Table VII: adapters
    Experiment("lora", "plain LoRA in the depth ViT (ref: alpha 1, s = 0.25)", overlay=_abl("lora")),
    Experiment("vera", "VeRA in the depth ViT (shared frozen A, B; trainable vectors)", overlay=_abl("vera")),
    Experiment("dvlora", "DV-LoRA in the depth ViT (A, B for 20,000 steps, then the vectors)", overlay=_abl("dvlora")),
    Experiment("init_uniform", "RVLoRA with a, b initialised uniform", overlay=_abl("init_uniform")),
    Experiment("init_kaiming_normal", "RVLoRA with a, b initialised Kaiming normal",
               overlay=_abl("init_kaiming_normal")),
    Experiment("targets_attn", "RVLoRA on the attention qkv only", overlay=_abl("targets_attn")),
    Experiment("targets_attn_mlp", "RVLoRA on attention qkv and the MLPs", overlay=_abl("targets_attn_mlp")),
    # Table IX: rank
    Experiment("rank2", "RVLoRA rank 2 (alpha = rank as the authors: s = 1)", overlay=_abl("rank2")),
    Experiment("rank8", "RVLoRA rank 8 (alpha = rank as the authors: s = 1)", overlay=_abl("rank8")),
    # Table X: Res-DSC count
    Experiment("res_dsc2", "2 Res-DSC (after the 6th and 12th blocks = 0-based 5, 11)", overlay=_abl("res_dsc2")),
    Experiment("res_dsc12", "12 Res-DSC (after every block)", overlay=_abl("res_dsc12")),
    # Table XI: λ_mes
    Experiment("mes_1e-3", "λ_mes = 0.001", overlay=_abl("mes_1e-3")),
    Experiment("mes_1e-2", "λ_mes = 0.01", overlay=_abl("mes_1e-2")),
    # Table XIII: degraded masks
    Experiment("masks_degraded", "L_mes with SAM masks degraded online, per batch, as the authors (random "
               "dilation/erosion + block noise; --mask_perturbation online)", overlay=_abl("masks_online")),
    Experiment("masks_degraded_offline", "L_mes with SAM mask files degraded once, offline (a variant, not the "
               "authors' procedure)",
               extra_args=("--mask_dir", "$SCARED/sam_masks_degraded"),
               prepare=("python scripts/generate_masks.py --data_path \"$SCARED\" --split endovis --degrade "
                        "--source_mask_dir \"$SCARED/sam_masks\" --mask_dir \"$SCARED/sam_masks_degraded\"",),
               notes="Not in the paper's table: the authors perturb the masks online (`masks_degraded`). Here the "
                     "normal masks (docs/reproduction.md §3, `$SCARED/sam_masks`) are degraded once by "
                     "scripts/generate_masks.py --degrade (random dilation/erosion of every region up to 5 px and "
                     "16 px noise blocks over 5 % of the image, seeded per frame from --seed; see its --degrade_* "
                     "options), so every epoch sees the same degraded map; only --mask_dir changes."),
)}

OURS = (0.050, 0.317, 4.141, 0.070, 0.982, 0.999, 1.000)
SAM_MODULES = "DA (pre / RVLoRA / Res-DSC) · SAM (pre / RVLoRA / Res-DSC) · L_mes"

PAPER_TABLES: Dict[str, PaperTable] = {t.key: t for t in (
    PaperTable("scared", "II", "tabscared", "SCARED (train and test on SCARED) and depth-network size",
               DEPTH_COLUMNS + PARAM_COLUMNS, (
                   Row("Monodepth2", (0.065, 0.560, 5.682, 0.092, 0.959, 0.996, 0.999, 14.84, 14.84)),
                   Row("AF-SfMLearner", (0.060, 0.443, 4.964, 0.082, 0.973, 0.998, 1.000, 14.84, 14.84)),
                   Row("IID-SfMLearner", (0.058, 0.430, 4.808, 0.080, 0.972, 0.998, 0.999, 14.84, 14.84)),
                   Row("MonoPCC", (0.053, 0.368, 4.616, 0.075, 0.981, 0.998, 1.000, None, None)),
                   Row("Depth Anything Model", (0.086, 0.927, 6.956, 0.112, 0.929, 0.993, 0.999, 97.50, 97.50),
                       run="depth_anything_zeroshot"),
                   Row("EndoDAC", (0.051, 0.355, 4.442, 0.073, 0.979, 0.998, 1.000, 99.09, 1.66)),
                   Row("Ours (EndoUFM)", OURS + (99.10, 1.67), run="endoufm_scared"),
               ), notes="Total/Train. (M) of our rows come from scripts/count_params.py (eval/params.json)."),
    PaperTable("hamlyn", "III", "tabhamlyn", "Hamlyn (train and test on Hamlyn)", DEPTH_COLUMNS, (
        Row("Monodepth2", (0.094, 0.718, 5.566, 0.118, 0.921, 0.997, 0.999)),
        Row("AF-SfMLearner", (0.087, 0.656, 5.134, 0.108, 0.925, 0.998, 0.999)),
        Row("IID-SfMLearner", (0.085, 0.619, 5.055, 0.106, 0.936, 0.998, 0.999)),
        Row("MonoPCC", (0.083, 0.550, 4.942, 0.106, 0.959, 0.997, 0.999)),
        Row("Depth Anything Model", (0.099, 0.979, 6.193, 0.125, 0.901, 0.989, 0.998), run="depth_anything_zeroshot",
            result="depth_hamlyn"),
        Row("EndoDAC", (0.088, 0.666, 5.203, 0.109, 0.929, 0.998, 0.999)),
        Row("Ours (EndoUFM)", (0.071, 0.445, 4.280, 0.089, 0.973, 0.998, 0.999), run="endoufm_hamlyn",
            result="depth_hamlyn"),
    ), notes="The paper's Hamlyn split (12,796 / 2,076 / 2,319 frames) is not released; ours is generated "
             "(docs/datasets.md), so these numbers are not directly comparable."),
    PaperTable("servct", "IV", "tabservct", "SCARED → SERV-CT (zero-shot)", DEPTH_COLUMNS, (
        Row("Monodepth2", (0.149, 3.808, 17.361, 0.200, 0.736, 0.936, 0.993)),
        Row("AF-SfMLearner", (0.124, 2.233, 13.125, 0.155, 0.845, 0.985, 1.000)),
        Row("IID-SfMLearner", (0.138, 1.762, 9.054, 0.166, 0.805, 0.988, 1.000)),
        Row("MonoPCC", (0.089, 1.141, 9.527, 0.113, 0.927, 0.999, 1.000)),
        Row("Depth Anything Model", (0.125, 2.984, 13.163, 0.145, 0.850, 0.970, 0.995), run="depth_anything_zeroshot",
            result="depth_servct"),
        Row("EndoDAC", (0.082, 1.088, 9.208, 0.109, 0.934, 0.998, 1.000)),
        Row("Ours (EndoUFM)", (0.072, 0.826, 8.098, 0.095, 0.962, 0.999, 1.000), run="endoufm_scared",
            result="depth_servct"),
    )),
    PaperTable("endonerf", "V", "tabendonerf", "SCARED → EndoNeRF (zero-shot)", DEPTH_COLUMNS, (
        Row("Monodepth2", (0.223, 5.484, 19.417, 0.278, 0.543, 0.885, 0.993)),
        Row("AF-SfMLearner", (0.249, 6.898, 21.388, 0.308, 0.571, 0.815, 0.971)),
        Row("IID-SfMLearner", (0.225, 5.760, 19.958, 0.286, 0.542, 0.881, 0.994)),
        Row("MonoPCC", (0.210, 5.070, 19.250, 0.274, 0.547, 0.891, 0.995)),
        Row("Depth Anything Model", (0.230, 5.669, 21.061, 0.266, 0.504, 0.923, 0.995), run="depth_anything_zeroshot",
            result="depth_endonerf"),
        Row("EndoDAC", (0.161, 3.017, 16.061, 0.203, 0.725, 0.974, 0.998)),
        Row("Ours (EndoUFM)", (0.163, 2.926, 15.818, 0.207, 0.728, 0.976, 0.997), run="endoufm_scared",
            result="depth_endonerf"),
    )),
    PaperTable("ablation", "VI", "tabablation", "Ablation of the modules (SCARED)", DEPTH_COLUMNS, (
        Row("✗ ✗ ✗ · ✗ ✗ ✗ · ✗", (0.058, 0.430, 4.808, 0.080, 0.972, 0.998, 0.999)),
        Row("✓ ✗ ✗ · ✗ ✗ ✗ · ✗", (0.085, 0.915, 7.182, 0.116, 0.936, 0.991, 0.996), run="da_frozen_no_sam"),
        Row("✓ ✓ ✗ · ✗ ✗ ✗ · ✗", (0.052, 0.352, 4.363, 0.072, 0.979, 0.998, 1.000), run="da_rvlora_no_sam"),
        Row("✓ ✓ ✓ · ✗ ✗ ✗ · ✗", (0.051, 0.335, 4.305, 0.071, 0.982, 0.998, 1.000), run="da_full_no_sam"),
        Row("✓ ✓ ✓ · ✓ ✗ ✗ · ✗", (0.055, 0.383, 4.561, 0.077, 0.972, 0.998, 1.000), run="sam_frozen"),
        Row("✓ ✓ ✓ · ✓ ✓ ✗ · ✗", (0.051, 0.329, 4.199, 0.070, 0.981, 0.998, 1.000), run="no_mes"),
        Row("✓ ✓ ✓ · ✓ ✓ ✓ · ✗", (0.055, 0.414, 4.742, 0.077, 0.975, 0.997, 1.000), run="sam_res_dsc"),
        Row("✓ ✓ ✓ · ✓ ✓ ✗ · ✓", OURS, run="endoufm_scared"),
    ), label_header=SAM_MODULES,
        notes="Row 1 (no foundation model at all) is IID-SfMLearner (its numbers equal Table II's IID row): a "
              "ResNet depth and decomposition network this code does not contain; rerun IID-SfMLearner's code."),
    PaperTable("adapters", "VII", "tablora", "Adapter method, a/b initialisation and adapted layers (SCARED)",
               DEPTH_COLUMNS, (
                   Row("LoRA methods: LoRA", (0.050, 0.321, 4.182, 0.070, 0.980, 0.998, 1.000), run="lora"),
                   Row("LoRA methods: VeRA", (0.056, 0.414, 4.726, 0.078, 0.972, 0.997, 0.999), run="vera"),
                   Row("LoRA methods: DV-LoRA", (0.052, 0.346, 4.301, 0.072, 0.980, 0.998, 1.000), run="dvlora"),
                   Row("LoRA methods: RVLoRA (Ours)", OURS, run="endoufm_scared"),
                   Row("a, b init: Uniform", (0.054, 0.395, 4.634, 0.076, 0.979, 0.997, 1.000), run="init_uniform"),
                   Row("a, b init: Kaiming Normal", (0.052, 0.349, 4.336, 0.073, 0.975, 0.998, 1.000),
                       run="init_kaiming_normal"),
                   Row("a, b init: Kaiming Uniform (Ours)", OURS, run="endoufm_scared"),
                   Row("Layers: Attention only", (0.052, 0.353, 4.426, 0.073, 0.975, 0.998, 1.000), run="targets_attn"),
                   Row("Layers: Attention & MLPs", (0.052, 0.337, 4.224, 0.072, 0.977, 0.999, 1.000),
                       run="targets_attn_mlp"),
                   Row("Layers: MLPs only (Ours)", OURS, run="endoufm_scared"),
               ), label_header="Setting",
        notes="The three groups share the final model's rows; bold is computed over the whole table. The adapter "
              "changes apply to the depth ViT only (the SAM branch keeps RVLoRA r 4 on its last 3 blocks): the "
              "paper does not say that the SAM adapter changed too."),
    PaperTable("zeroshot_lora", "VIII", "tabpretrainedlora", "LoRA vs RVLoRA, trained on SCARED, tested zero-shot",
               DEPTH_COLUMNS, (
                   Row("SERV-CT: LoRA", (0.103, 1.620, 10.923, 0.129, 0.902, 0.989, 1.000), run="lora",
                       result="depth_servct"),
                   Row("SERV-CT: RVLoRA (Ours)", (0.072, 0.826, 8.098, 0.095, 0.962, 0.999, 1.000),
                       run="endoufm_scared", result="depth_servct"),
                   Row("EndoNeRF: LoRA", (0.176, 3.467, 17.014, 0.216, 0.678, 0.973, 0.997), run="lora",
                       result="depth_endonerf"),
                   Row("EndoNeRF: RVLoRA (Ours)", (0.163, 2.926, 15.818, 0.207, 0.728, 0.976, 0.997),
                       run="endoufm_scared", result="depth_endonerf"),
               ), label_header="Test set: adapter"),
    PaperTable("rank", "IX", "tabrankablation", "RVLoRA rank (4 Res-DSC after blocks 3, 6, 9, 12)", DEPTH_COLUMNS, (
        Row("2", (0.060, 0.503, 5.248, 0.085, 0.968, 0.995, 0.999), run="rank2"),
        Row("4 (Ours)", OURS, run="endoufm_scared"),
        Row("8", (0.052, 0.327, 4.168, 0.071, 0.978, 0.999, 1.000), run="rank8"),
    ), label_header="Rank for RVLoRA"),
    PaperTable("res_dsc", "X", "tabresdscablation", "Number of Res-DSC modules (rank 4)", DEPTH_COLUMNS, (
        Row("2 (after the 6th and 12th blocks)", (0.056, 0.386, 4.582, 0.077, 0.975, 0.997, 1.000), run="res_dsc2"),
        Row("4 (after the 3rd, 6th, 9th, 12th; Ours)", OURS, run="endoufm_scared"),
        Row("12 (after all 12 blocks)", (0.053, 0.366, 4.394, 0.075, 0.970, 0.998, 1.000), run="res_dsc12"),
    ), label_header="Num of Res-DSC"),
    PaperTable("lambda_mes", "XI", "tabmasklossweight", "Weight of L_mes (SCARED)", DEPTH_COLUMNS, (
        Row("0.001", (0.051, 0.326, 4.198, 0.070, 0.977, 0.999, 1.000), run="mes_1e-3"),
        Row("0.003 (Ours)", OURS, run="endoufm_scared"),
        Row("0.01", (0.050, 0.330, 4.223, 0.070, 0.981, 0.998, 1.000), run="mes_1e-2"),
    ), label_header="λ_mes"),
    PaperTable("pose", "XII", "tabpose", "Pose: 5-frame ATE on SCARED sequences", POSE_COLUMNS, (
        Row("AF-SfMLearner", (0.0440, 0.0558, 0.0544)),
        Row("MonoPCC", (0.0596, 0.0617, 0.0825)),
        Row("EndoDAC", (0.0439, 0.0577, 0.0529)),
        Row("Ours (EndoUFM)", (0.0424, 0.0537, 0.0516), run="endoufm_scared", result="pose_sequence1"),
    ), notes="Only two SCARED pose sequences are published (splits/endovis/test_files_sequence{1,2}.txt: "
             "dataset5/keyframe4 and dataset3/keyframe4); the paper's Seq 3 is not identified, so its column stays "
             "empty for our runs. The paper does not say which published sequence is its Seq 1/2: EndoDAC's "
             "released predictions give ATE 0.078 (sequence1) and 0.049 (sequence2) with this protocol, not the "
             "paper's 0.0439 / 0.0577 (REFERENCE §8)."),
    PaperTable("masks", "XIII", "tabmaskrobust", "Robustness to degraded SAM masks (SCARED)", DEPTH_COLUMNS, (
        Row("w/o λ_mes", (0.051, 0.329, 4.199, 0.070, 0.981, 0.998, 1.000), run="no_mes"),
        Row("w/ λ_mes, degraded masks*", (0.051, 0.326, 4.195, 0.070, 0.982, 0.999, 1.000), run="masks_degraded"),
        Row("w/ λ_mes (Ours)", OURS, run="endoufm_scared"),
    ), label_header="", notes="* random morphological perturbations and block-wise noise on the auto-generated masks. "
                              "'w/o λ_mes' is the same run as Table VI row 6."),
)}


def _check_registry() -> None:
    for t in PAPER_TABLES.values():
        for r in t.rows:
            if len(r.paper) != len(t.columns):
                raise AssertionError(f"table {t.key} row {r.label!r}: {len(r.paper)} numbers for {len(t.columns)} columns")
            if r.run is not None and r.run not in EXPERIMENTS:
                raise AssertionError(f"table {t.key} row {r.label!r}: unknown experiment {r.run!r}")


_check_registry()


def table_stems(table: PaperTable, row: Row) -> List[str]:
    """The result files a row reads (per column: the column's source or the row's result)."""
    return [c.source or row.result for c in table.columns]


def experiment_evaluations(name: str) -> List[str]:
    """The evaluation stems the tables need for experiment ``name`` (its own test set first)."""
    exp = EXPERIMENTS[name]
    stems: List[str] = [] if not exp.trains else [f"depth_{exp.dataset}"]
    for t in PAPER_TABLES.values():
        for r in t.rows:
            if r.run == name:
                for s in table_stems(t, r):
                    if s not in stems and (s in EVALUATIONS or (s == "params" and exp.trains)):
                        stems.append(s)
    return stems


# ==================================================================================================
# reading run folders
# ==================================================================================================

SEED_PATTERN = re.compile(r"^(?P<name>.+?)_seed(?P<seed>\d+)$")
PATH_OPTIONS = frozenset({"depth_anything_ckpt", "medsam_ckpt", "pose_ckpt", "mask_dir"})


@dataclass
class RunResults:
    """One run folder: its name, seed (from ``<name>_seed<k>`` or opts.json), options and result files."""

    name: str
    path: Optional[str]
    results: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    opts: Optional[Dict[str, Any]] = None

    @property
    def seed(self) -> Optional[int]:
        m = SEED_PATTERN.match(self.name)
        if m:
            return int(m.group("seed"))
        if self.opts is not None and "seed" in self.opts:
            return int(self.opts["seed"])
        return None

    @property
    def base_name(self) -> str:
        m = SEED_PATTERN.match(self.name)
        return m.group("name") if m else self.name


def load_result_json(path: str) -> Dict[str, Any]:
    """Read one evaluation JSON; it must be an object, and a depth_*/pose_* file must hold its metrics."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{path}: not valid JSON ({exc})") from None
    except OSError as exc:
        raise ResultsError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise ResultsError(f"{path}: expected a JSON object of metrics, got {type(data).__name__}")
    stem = os.path.splitext(os.path.basename(path))[0]
    required = DEPTH_KEYS if stem.startswith("depth_") else POSE_KEYS[:1] if stem.startswith("pose_") else ()
    missing = [k for k in required if k not in data]
    if missing:
        raise ResultsError(f"{path}: a {stem.split('_')[0]} result must hold {list(required)}; missing {missing}")
    return data


def _read_run(folder: str) -> RunResults:
    folder = os.path.abspath(folder)
    run = RunResults(name=os.path.basename(folder), path=folder)
    opts_path = os.path.join(folder, "opts.json")
    if os.path.isfile(opts_path):
        with open(opts_path) as f:
            run.opts = json.load(f)
    for path in sorted(glob.glob(os.path.join(folder, "eval", "*.json"))):
        run.results[os.path.splitext(os.path.basename(path))[0]] = load_result_json(path)
    return run


def find_runs(runs_dirs: Sequence[str] = (), run_dirs: Sequence[str] = (),
              json_files: Sequence[str] = ()) -> List[RunResults]:
    """Collect runs.

    - ``runs_dirs``: folders of run folders (``--log_dir``): every ``<runs_dir>/<run>/eval/*.json``;
    - ``run_dirs``: run folders given one by one (their ``eval/*.json``);
    - ``json_files``: ``RUN=PATH`` pairs, a single result file attributed to run ``RUN`` (its stem, e.g.
      ``depth_scared``, is the file name without ``.json``).
    Runs without any result file are skipped from ``runs_dirs`` and an error when named in ``run_dirs``.
    """
    runs: Dict[str, RunResults] = {}

    def add(run: RunResults) -> None:
        if run.name in runs and runs[run.name].path != run.path and run.path is not None:
            raise ResultsError(f"two run folders are named {run.name!r}: {runs[run.name].path} and {run.path}")
        if run.name in runs:
            runs[run.name].results.update(run.results)
        else:
            runs[run.name] = run

    for root in runs_dirs:
        if not os.path.isdir(root):
            raise ResultsError(f"runs folder not found: {root}")
        for folder in sorted(glob.glob(os.path.join(root, "*", ""))):
            run = _read_run(folder)
            if run.results:
                add(run)
    for folder in run_dirs:
        if not os.path.isdir(folder):
            raise ResultsError(f"run folder not found: {folder}")
        run = _read_run(folder)
        if not run.results:
            raise ResultsError(f"{folder}: no evaluation results (expected {os.path.join(folder, 'eval', '*.json')})")
        add(run)
    for item in json_files:
        if "=" not in item:
            raise ResultsError(f"--json {item!r}: expected RUN=PATH (e.g. endoufm_scared_seed314=out/depth_scared.json)")
        name, path = item.split("=", 1)
        stem = os.path.splitext(os.path.basename(path))[0]
        run = runs.get(name) or RunResults(name=name, path=None)
        run.results[stem] = load_result_json(path)
        runs[name] = run
    return list(runs.values())


def _opts_key(opts: Mapping[str, Any]) -> str:
    key = {}
    for k, v in opts.items():
        if k in GROUPING_IGNORES:
            continue
        if k in PATH_OPTIONS:
            v = os.path.basename(str(v)) if v else None
        key[k] = v
    return json.dumps(key, sort_keys=True, default=str)


def group_runs(runs: Sequence[RunResults], by: str = "name") -> Dict[str, List[RunResults]]:
    """Group repeated runs: ``by="name"``: ``<name>_seed<k>`` → ``<name>`` (other names are their own group);
    ``by="opts"``: runs whose ``opts.json`` agree apart from the seed and the bookkeeping options
    (``options.GROUPING_IGNORES``; checkpoint and mask paths compared by file name). Groups are named after their
    first run's name without the seed suffix."""
    groups: Dict[str, List[RunResults]] = {}
    if by == "name":
        for run in sorted(runs, key=lambda r: r.name):
            groups.setdefault(run.base_name, []).append(run)
        return groups
    if by != "opts":
        raise ValueError(f"group_by must be 'name' or 'opts', got {by!r}")
    keyed: Dict[str, List[RunResults]] = {}
    for run in sorted(runs, key=lambda r: r.name):
        if run.opts is None:
            raise ResultsError(f"run {run.name!r} has no opts.json ({run.path}); group it by name instead")
        keyed.setdefault(_opts_key(run.opts), []).append(run)
    for members in keyed.values():
        name = members[0].base_name
        while name in groups:
            name += "'"
        groups[name] = members
    return groups


def _lookup(data: Mapping[str, Any], key: str) -> Optional[float]:
    value: Any = data
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    if value is None or isinstance(value, bool):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class Stat:
    mean: float
    std: Optional[float]  # sample std (ddof 1); None for a single run
    n: int


def aggregate(runs: Sequence[RunResults], stem: str, key: str, scale: float = 1.0) -> Optional[Stat]:
    """Mean ± sample std of ``key`` of file ``stem`` over the runs that have it (None if none has)."""
    values = [v * scale for v in (_lookup(r.results[stem], key) for r in runs if stem in r.results) if v is not None]
    if not values:
        return None
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return Stat(mean, std, n)


# ==================================================================================================
# rendering
# ==================================================================================================

_LATEX = {"✓": r"\checkmark", "✗": r"$\times$", "δ": r"$\delta$", "↓": r"$\downarrow$", "↑": r"$\uparrow$",
          "λ": r"$\lambda$", "→": r"$\rightarrow$", "·": r"$\cdot$", "±": r"$\pm$", "&": r"\&", "_": r"\_",
          "%": r"\%", "#": r"\#", "*": r"$^*$",
          "↳": r"$\hookrightarrow$", "–": "--"}


def _latex(text: str) -> str:
    return "".join(_LATEX.get(ch, ch) for ch in text)


def _best(values: Sequence[Optional[float]], column: Column) -> Optional[float]:
    if not column.bold:
        return None
    rounded = [round(v, column.decimals) for v in values if v is not None]
    if not rounded:
        return None
    return min(rounded) if column.lower_is_better else max(rounded)


def _cell(value: Optional[float], std: Optional[float], column: Column, bold: bool, fmt: str) -> str:
    if value is None:
        return "–" if fmt == "markdown" else "--"
    text = f"{value:.{column.decimals}f}"
    if fmt == "markdown":
        text = f"**{text}**" if bold else text
        return text + (f" ± {std:.{column.decimals}f}" if std is not None else "")
    text = rf"\textbf{{{text}}}" if bold else text
    return text + (rf" {{\scriptsize$\pm${std:.{column.decimals}f}}}" if std is not None else "")


# a rendered line: (label, run, n, [(value, std) per column], is one of our rows)
Line = Tuple[str, str, str, List[Tuple[Optional[float], Optional[float]]], bool]


def _render(title: str, headers: Sequence[str], lines: Sequence[Line], columns: Sequence[Column], fmt: str,
            notes: str = "") -> str:
    """``lines``: (label, run, n, [(value, std) per column], ours?). Bold = best per column within ours / paper."""
    best_ours = [_best([ln[3][j][0] for ln in lines if ln[4]], c) for j, c in enumerate(columns)]
    best_paper = [_best([ln[3][j][0] for ln in lines if not ln[4]], c) for j, c in enumerate(columns)]
    out: List[str] = []
    if fmt == "markdown":
        out.append(f"### {title}")
        out.append("")
        out.append("| " + " | ".join(headers) + " |")
        out.append("|" + "|".join("---" for _ in headers) + "|")
        for label, run, n, cells, ours in lines:
            best = best_ours if ours else best_paper
            body = [_cell(v, s, c, v is not None and round(v, c.decimals) == best[j], fmt)
                    for j, ((v, s), c) in enumerate(zip(cells, columns))]
            out.append("| " + " | ".join([label, run, n] + body) + " |")
        if notes:
            out.append("")
            out.append(notes)
        return "\n".join(out) + "\n"
    if fmt != "latex":
        raise ValueError(f"format must be 'markdown' or 'latex', got {fmt!r}")
    spec = "l l c|" + " ".join("c" for _ in columns)
    out.append(r"\begin{table*}[t]")
    out.append(r"  \centering")
    out.append(rf"  \caption{{{_latex(title)}}}")
    out.append(rf"  \begin{{tabular}}{{{spec}}}")
    out.append(r"    \hline")
    out.append("    " + " & ".join(_latex(h) for h in headers) + r" \\ \hline")
    for label, run, n, cells, ours in lines:
        best = best_ours if ours else best_paper
        body = [_cell(v, s, c, v is not None and round(v, c.decimals) == best[j], fmt)
                for j, ((v, s), c) in enumerate(zip(cells, columns))]
        out.append("    " + " & ".join([_latex(label), _latex(run), n] + body) + r" \\")
    out.append(r"    \hline")
    out.append(r"  \end{tabular}")
    out.append(r"\end{table*}")
    return "\n".join(out) + "\n"


def render_table(table: PaperTable, groups: Mapping[str, Sequence[RunResults]], fmt: str = "markdown",
                 paper_rows: bool = True) -> str:
    """The paper's table ``table`` with our results (from ``groups``: group name → runs) beside the paper's.

    Each reproducible row gives an "ours" line (mean ± std over the group's runs that have the result, ``n``
    the number of runs) and the paper's line; rows of other methods give the paper's line only.
    """
    lines = []
    for row in table.rows:
        if row.run is not None:
            members = groups.get(row.run, [])
            cells, ns = [], set()
            for col in table.columns:
                st = aggregate(members, col.source or row.result, col.key, col.scale)
                cells.append((st.mean, st.std) if st else (None, None))
                if st:
                    ns.add(st.n)
            n = "/".join(str(k) for k in sorted(ns)) if ns else "0"
            lines.append((row.label, row.run, n, cells, True))
        if paper_rows or row.run is None:
            tag = "paper" if row.run is not None else "paper (other code)"
            lines.append((row.label if row.run is None else f"↳ {row.label}", tag, "",
                          [(v, None) for v in row.paper], False))
    headers = [table.label_header or "Row", "run", "n"] + [c.header for c in table.columns]
    title = f"Table {table.number} ({table.label}): {table.title}"
    return _render(title, headers, lines, table.columns, fmt, table.notes)


def render_runs_table(groups: Mapping[str, Sequence[RunResults]], stem: str, fmt: str = "markdown") -> str:
    """Every group that has result ``stem``, as one table (for new ablations outside the paper's tables)."""
    if stem.startswith("depth_"):
        columns: Tuple[Column, ...] = DEPTH_COLUMNS
    elif stem.startswith("pose_"):
        columns = (Column("ate_mean", "ATE ↓", True, 4), Column("ate_std", "ATE std", True, 4),
                   Column("re_mean", "RE ↓", True, 4), Column("direction_cosine_median", "dir. cos ↑", False, 3),
                   Column("trajectory_rmse", "traj. RMSE ↓", True, 3))
    elif stem == "params":
        columns = PARAM_COLUMNS
    else:
        raise ResultsError(f"--stem {stem!r}: expected depth_<dataset>, pose_<sequence> or params")
    lines = []
    for name, members in sorted(groups.items()):
        if not any(stem in r.results for r in members):
            continue
        cells, ns = [], set()
        for col in columns:
            st = aggregate(members, stem, col.key, col.scale)
            cells.append((st.mean, st.std) if st else (None, None))
            if st:
                ns.add(st.n)
        lines.append((name, ", ".join(r.name for r in members if stem in r.results),
                      "/".join(map(str, sorted(ns))) or "0", cells, True))
    if not lines:
        raise ResultsError(f"no run has a result named {stem!r} (eval/{stem}.json)")
    return _render(f"All runs: {stem}", ["group", "runs", "n"] + [c.header for c in columns], lines, columns, fmt)


# ==================================================================================================
# commands and the experiments document
# ==================================================================================================


def _join(args: Sequence[str], indent: str = "    ", width: int = 100) -> str:
    """Shell words wrapped with backslashes between options (an option stays with its values); words
    holding a shell variable are double-quoted."""
    units: List[List[str]] = []
    for a in args:
        w = f'"{a}"' if "$" in a else shlex.quote(a)
        if not units or a.startswith("--"):
            units.append([w])
        else:
            units[-1].append(w)
    lines, cur = [], ""
    for unit in units:
        piece = " ".join(unit)
        if cur and len(cur) + 1 + len(piece) > width:
            lines.append(cur + " \\")
            cur = indent + piece
        else:
            cur = piece if not cur else cur + " " + piece
    lines.append(cur)
    return "\n".join(lines)


def run_name(exp: Experiment, seed_var: str = "$SEED") -> str:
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


def _overlay_options(path: str) -> Dict[str, Any]:
    import yaml

    with open(path) as f:
        return yaml.safe_load(f) or {}


def _repo_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _commands_block(exp: Experiment) -> str:
    lines = ["```bash"]
    if exp.prepare:
        lines.append("# once, before training")
        lines += list(exp.prepare)
    if exp.trains:
        lines.append(f"for SEED in {' '.join(map(str, SEEDS))}; do")
        lines.append("  " + _join(train_command(exp), indent="      "))
        lines.append(f"  W=$(python scripts/collect_results.py --best_weights \"runs/{run_name(exp)}\")")
        for cmd in evaluation_commands(exp):
            lines.append("  " + _join(cmd, indent="      "))
        lines.append("done")
    else:
        for cmd in evaluation_commands(exp):
            lines.append(_join(cmd))
    lines.append("```")
    return "\n".join(lines)


def _paper_markdown(table: PaperTable) -> str:
    head = [table.label_header or "Row", "run (experiment)"] + [c.header for c in table.columns]
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in table.rows:
        run = f"`{r.run}`" + ("" if r.result == "depth_scared" or table.key == "pose" else f" → `{r.result}`") \
            if r.run else "— (another method's code)"
        vals = ["–" if v is None else f"{v:.{c.decimals}f}" for v, c in zip(r.paper, table.columns)]
        out.append("| " + " | ".join([r.label, run] + vals) + " |")
    return "\n".join(out)


DOC_HEADER = """\
# Experiments: every table of the paper as commands

<!-- Generated from endoufm/results.py (EXPERIMENTS, PAPER_TABLES) by
     `python scripts/collect_results.py --write_experiments_doc docs/experiments.md`. Do not edit by hand:
     tests/test_experiments.py checks that this file equals the rendering. -->

Every row of the paper's tables that concerns EndoUFM (its comparisons and every ablation) is an
*experiment*: a base config (`configs/endoufm_scared.yaml` or `configs/endoufm_hamlyn.yaml`) plus, for an
ablation, one overlay from `configs/ablations/` (`--config` is given twice; the overlay wins), the pretrained
checkpoints the run is given, and the evaluations its tables need. The paper's numbers stand beside each row
(table numbers follow the order of the tables in `EndoUFM.tex`: Table I defines the metrics — implemented
in `endoufm/evaluation/depth.py` — and Tables II–XIII hold results; every number below was checked against
the `.tex`). The paper reports the mean of three runs: every training command loops over three seeds
(`<name>_seed<k>`), and `scripts/collect_results.py` reports mean ± std over them.

Shell variables used below (set them once):

```bash
SCARED=/data/SCARED          # prepared SCARED (scripts/prepare_scared.py; docs/datasets.md)
HAMLYN=/data/hamlyn          # rectified Hamlyn release
SERVCT=/data/SERV-CT         # SERV-CT (test only)
ENDONERF=/data/EndoNeRF      # EndoNeRF (test only)
CKPT=/data/checkpoints       # depth_anything_vitb14.pth, medsam_vit_b.pth, resnet18-f37072fd.pth
```

Where results go: each evaluation writes `runs/<run>/eval/<stem>.json` — `depth_<dataset>.json`
(`evaluate_depth.py --output_json`), `pose_<sequence>.json` (`evaluate_pose.py --output_json`),
`params.json` (`scripts/count_params.py --output_json`). The evaluated weights are the run's val-selected
`models/best.json` entry (`collect_results.py --best_weights RUN` prints that folder; it falls back to
`models/weights_last` with a warning). Then

```bash
python scripts/collect_results.py --runs_dir runs --table all            # every table, Markdown
python scripts/collect_results.py --runs_dir runs --table ablation --format latex
python scripts/collect_results.py --runs_dir runs --stem depth_scared   # every run, for new ablations
```

prints each table in the paper's layout: per row our mean ± std over the seeds (`n` = number of runs) and
the paper's row (`↳ … paper`); bold marks the best of our rows and, separately, the best of the paper's rows.

"Not pretrained" means the train command leaves the checkpoint option out (random weights; the builder
draws them from `--seed`). A config cannot unset a checkpoint given on the command line, so copy the
commands as they are.

All runs are SCARED runs unless the experiment says Hamlyn. The time and memory a run needs:
`docs/reproduction.md`.
"""

DISCUSSION = """\
## Discussion — scale robustness of LoRA vs RVLoRA (Fig. `figtsne`)

The paper shows, as a t-SNE plot, that RVLoRA keeps the features of a frame and of its rescaled variants
(interpolation resizing, centre cropping) together while LoRA lets them drift. `scripts/scale_robustness.py`
measures it: the mean cosine distance between the pooled tapped ViT features of each frame and of its
variants, per mode and scale, and relative to the distance between different frames (so that a model with
image-independent features cannot look robust), plus a 2-D PCA plot with each frame joined to its variants.
There is no paper number; compare the `lora` and `endoufm_scared` runs of the same seed:

```bash
for SEED in 314 315 316; do
  python scripts/scale_robustness.py \\
      --weights "$(python scripts/collect_results.py --best_weights runs/lora_seed$SEED)" \\
                "$(python scripts/collect_results.py --best_weights runs/endoufm_scared_seed$SEED)" \\
      --labels LoRA RVLoRA --frames "$SCARED/dataset6/keyframe4/image_02/data" --every 20 --max_frames 64 \\
      --output_json "runs/drift_seed$SEED.json" --plot "runs/drift_seed$SEED.png"
done
```

The Res-DSC frequency analysis (Fig. `figresfrequency`) has no script here.

"""

NOT_REPRODUCIBLE = """\
## What this code cannot reproduce, and the approximations

- **Table VI row 1** (no foundation model at all): a ResNet depth network and IID-SfMLearner's ResNet
  decomposition network; its numbers are exactly IID-SfMLearner's (Table II). There is no option for a CNN
  depth or decomposition network here (and none may be invented in a config): run IID-SfMLearner's code.
- **"SegmentAnything ✗" (Table VI rows 2–4)**: approximated by a random-weight SAM ViT-B, no adapter, decoder
  fully trained (`decomp_decoder_train: all`) — see the note of those entries.
- **"Depth Anything pre-trained ✓, RVLoRA ✗" (row 2)**: the ViT and the DPT reassemble/fusion stay frozen and
  only the four disparity heads train (`depth_adapter: none`, no Res-DSC). The paper does not say whether
  that row trained more; add `--train_dpt true` to train the reassemble/fusion layers as well. There is no
  option to fine-tune the whole ViT.
- **Depth Anything or MedSAM not pretrained but adapted** is not a paper row; it is the base command without
  `--depth_anything_ckpt` (or without `--medsam_ckpt`), if you want it.
- **Other methods' rows** (Monodepth2, AF-SfMLearner, IID-SfMLearner, MonoPCC, EndoDAC) come from their own
  code; they are printed as the paper's numbers for comparison only.
- **Table XII Seq 3**: not identifiable from the published splits (see the table's note).
- **Hamlyn (Table III)**: the authors' split is not released; ours is generated, so the numbers compare only
  roughly.
- The paper's own differences from the authors' code (and ours from both): `docs/paper_vs_code.md`.
"""


def _experiment_section(exp: Experiment, root: str) -> List[str]:
    """The ``### name`` section of one experiment in docs/experiments.md: what it changes, its commands."""
    out = [f"### `{exp.name}` — {exp.summary}\n"]
    if exp.overlay:
        opts = _overlay_options(os.path.join(root, exp.overlay))
        changes = ", ".join(f"`{k}: {json.dumps(v)}`" for k, v in opts.items())
        out.append(f"Overlay `{exp.overlay}`: {changes}.")
    elif exp.trains:
        out.append(f"Base config `{exp.base}` as it is.")
    else:
        out.append("Evaluation only (no training).")
    missing = [f"`--{c}`" for c in ALL_CKPTS if c not in exp.checkpoints]
    if exp.trains and missing:
        out.append(f"Not pretrained (left out of the command): {', '.join(missing)}.")
    if exp.extra_args:
        out.append(f"Extra options: `{' '.join(exp.extra_args)}`.")
    if exp.notes:
        out.append(exp.notes)
    out += ["", _commands_block(exp), ""]
    return out


def render_experiments_doc() -> str:
    """The whole ``docs/experiments.md`` (from the registry and the overlay files)."""
    root = _repo_root()
    out = [DOC_HEADER]
    described: set = set()
    for t in PAPER_TABLES.values():
        out.append(f"## Table {t.number} — {t.title} (`{t.label}`; `--table {t.key}`)\n")
        out.append(_paper_markdown(t))
        out.append("")
        if t.notes:
            out.append(t.notes + "\n")
        earlier = sorted({r.run for r in t.rows if r.run in described})
        if earlier:
            out.append("Runs of earlier tables (their commands are above; the evaluations this table reads are "
                       "already in them): " + ", ".join(f"`{name}`" for name in earlier) + ".\n")
        for r in t.rows:
            if r.run is None or r.run in described:
                continue
            described.add(r.run)
            out.extend(_experiment_section(EXPERIMENTS[r.run], root))
    variants = [e for e in EXPERIMENTS.values() if e.name not in described]
    if variants:
        out.append("## Variants (not rows of the paper's tables)\n")
        for exp in variants:
            out.extend(_experiment_section(exp, root))
    out.append(DISCUSSION)
    out.append(NOT_REPRODUCIBLE)
    return "\n".join(out).rstrip() + "\n"


# ==================================================================================================
# command line
# ==================================================================================================


_CLI_DESCRIPTION = """Collect evaluation JSONs from run folders into the paper's tables (Markdown / LaTeX).

    python scripts/collect_results.py --runs_dir runs --table all             # every paper table
    python scripts/collect_results.py --runs_dir runs --table ablation --format latex
    python scripts/collect_results.py --run runs/lora_seed314 --stem depth_servct
    python scripts/collect_results.py --best_weights runs/endoufm_scared_seed314   # the val-selected weights_N
"""


def build_arg_parser() -> argparse.ArgumentParser:
    from .options import new_parser

    p = new_parser(_CLI_DESCRIPTION)
    p.add_argument("--runs_dir", type=str, action="append", default=[],
                   help="folder of run folders (a --log_dir); reads <runs_dir>/<run>/eval/*.json (repeatable)")
    p.add_argument("--run", type=str, action="append", default=[],
                   help="one run folder (reads <run>/eval/*.json; repeatable)")
    p.add_argument("--json", type=str, action="append", default=[], metavar="RUN=PATH",
                   help="one result file for run RUN; the file name (e.g. depth_scared.json) says what it is")
    p.add_argument("--table", type=str, default="all",
                   help=f"paper table to print: one of {sorted(PAPER_TABLES)}, 'all' or 'none'")
    p.add_argument("--stem", type=str, action="append", default=[],
                   help="also print every run's results of this file stem (e.g. depth_scared, pose_sequence1)")
    p.add_argument("--format", type=str, default="markdown", choices=["markdown", "latex", "both"])
    p.add_argument("--group_by", type=str, default="name", choices=["name", "opts"],
                   help="repeated runs: by the <name>_seed<k> pattern, or by opts.json minus seed/bookkeeping")
    p.add_argument("--no_paper_rows", action="store_true", help="omit the paper's numbers for our rows")
    p.add_argument("--output", type=str, default=None, help="also write the printed text to this file")
    p.add_argument("--best_weights", type=str, default=None, metavar="RUN_DIR",
                   help="print the val-selected weights folder of a run and exit")
    p.add_argument("--write_experiments_doc", type=str, default=None, metavar="FILE",
                   help="render docs/experiments.md from the registry and exit")
    p.add_argument("--list", action="store_true", help="list the paper tables and experiments and exit")
    from .options import unify_booleans

    return unify_booleans(p)


def main(argv: Optional[Sequence[str]] = None) -> str:
    args = build_arg_parser().parse_args(argv)
    if args.best_weights:
        folder = best_weights_folder(args.best_weights)
        print(folder)
        return folder
    if args.write_experiments_doc:
        text = render_experiments_doc()
        with atomic_write(args.write_experiments_doc) as tmp, open(tmp, "w") as f:
            f.write(text)
        print(f"wrote {args.write_experiments_doc}")
        return text
    if args.list:
        lines = [f"{t.key:14s} Table {t.number:5s} {t.title}" for t in PAPER_TABLES.values()]
        lines += [""] + [f"{e.name:24s} {e.summary}" for e in EXPERIMENTS.values()]
        text = "\n".join(lines)
        print(text)
        return text
    if args.table not in PAPER_TABLES and args.table not in ("all", "none"):
        raise ResultsError(f"--table {args.table!r}: expected one of {sorted(PAPER_TABLES)}, 'all' or 'none'")
    if not (args.runs_dir or args.run or args.json):
        raise ResultsError("no results given: use --runs_dir DIR, --run RUN_DIR or --json RUN=PATH")
    runs = find_runs(args.runs_dir, args.run, args.json)
    if not runs:
        raise ResultsError(f"no run with eval/*.json found in {args.runs_dir + args.run}")
    groups = group_runs(runs, args.group_by)
    tables = list(PAPER_TABLES.values()) if args.table == "all" else (
        [] if args.table == "none" else [PAPER_TABLES[args.table]])
    formats = ["markdown", "latex"] if args.format == "both" else [args.format]
    parts = []
    for fmt in formats:
        for t in tables:
            parts.append(render_table(t, groups, fmt, paper_rows=not args.no_paper_rows))
        for stem in args.stem:
            parts.append(render_runs_table(groups, stem, fmt))
    text = "\n".join(parts)
    print(text)
    if args.output:
        with atomic_write(args.output) as tmp, open(tmp, "w") as f:
            f.write(text)
    return text
