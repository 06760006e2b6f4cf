"""The paper's experiments and tables as data: the registry every other module of the package reads.

- ``Experiment`` (``EXPERIMENTS``): one per training run (a base config plus an optional overlay in
  ``configs/ablations/``, the pretrained checkpoints it is given, extra options) or evaluation-only baseline;
- ``PaperTable`` / ``Row`` / ``Column`` (``PAPER_TABLES``): one per table of the paper (Tables II–XIII of
  ``EndoUFM.tex``; Table I only defines the metrics), whose rows carry the paper's numbers and name the
  experiment and the evaluation file (``eval/<stem>.json``) that reproduce them;
- ``Evaluation`` (``EVALUATIONS``): the evaluation script and dataset arguments that write each result file;
- the queries over them: ``table_stems`` (the files a row reads), ``experiment_evaluations`` (the files an
  experiment's rows need).
- the Discussion's scale-robustness study (Fig. ``figtsne``): its variant modes and default variant scales
  (``VARIANT_MODES``, ``DEFAULT_VARIANT_SCALES``; the study itself: ``scale_robustness``).

Plain data, no I/O: ``commands`` turns an experiment into its command lines, ``render`` renders
``docs/experiments.md`` from this registry, so the commands and the paper's numbers cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

__all__ = [
    "Column",
    "Row",
    "PaperTable",
    "Evaluation",
    "Experiment",
    "DEPTH_COLUMNS",
    "PARAM_COLUMNS",
    "POSE_COLUMNS",
    "CKPT_ARGS",
    "ALL_CKPTS",
    "DATA_VARS",
    "BASE_CONFIGS",
    "SEEDS",
    "EVALUATIONS",
    "EXPERIMENTS",
    "PAPER_TABLES",
    "VARIANT_MODES",
    "DEFAULT_VARIANT_SCALES",
    "table_stems",
    "experiment_evaluations",
]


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
# the project's defaults for SERV-CT / Hamlyn follow AF-SfMLearner (1-180 / 1-150). The paper's Hamlyn and
# zero-shot commands pass the paper's range explicitly, and SERV-CT is evaluated on the right view as the authors.
PAPER_RANGE = ("--eval_min_depth", "0.001", "--eval_max_depth", "150")

EVALUATIONS: Dict[str, Evaluation] = {
    "depth_scared": Evaluation("depth_scared", "evaluate_depth.py",
                               ("--dataset", "scared", "--data_path", "$SCARED", "--eval_split", "endovis")),
    "depth_hamlyn": Evaluation("depth_hamlyn", "evaluate_depth.py",
                               ("--dataset", "hamlyn", "--data_path", "$HAMLYN", "--eval_split", "hamlyn")
                               + PAPER_RANGE),
    "depth_servct": Evaluation("depth_servct", "evaluate_depth.py",
                               ("--dataset", "servct", "--data_path", "$SERVCT", "--eval_split", "all",
                                "--servct_view", "right") + PAPER_RANGE),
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

RELEASED_NOTE = ("The method's released SCARED weights, converted (docs/evaluation.md, \"Released "
                 "checkpoints\") and evaluated with this project's protocol, so every method's row comes from one "
                 "script. Put the release's weights_N files (encoder.pth, depth.pth; pose_encoder.pth, pose.pth for "
                 "the pose table) in $CKPT/{name}/. monodepth2's ResnetEncoder normalises its input ((x - 0.45) / "
                 "0.225), the converter's default for this layout; add --input_norm none to the prepare line if "
                 "the release was trained on [0, 1] frames.")


AUTHORS_RELEASED_NOTE = ("The EndoUFM authors' released depth_model.pth (their README's link), converted "
                         "(docs/evaluation.md, \"Released checkpoints\": adapter, rank and Res-DSC blocks read from "
                         "its keys) and evaluated with this project's protocol: does it give the paper's numbers "
                         "here? Put the file in $CKPT/endoufm_authors/. It holds the depth network only, so the "
                         "pose table has no row for it.")


def _released(name: str, summary: str, source: str = "monodepth2", notes: str = RELEASED_NOTE) -> Experiment:
    folder = f"$CKPT/converted/{name}"
    return Experiment(name, summary, trains=False, eval_args=("--load_weights_folder", folder),
                      prepare=(f"python scripts/convert_checkpoint.py --from {source} --input \"$CKPT/{name}\" "
                               f"--out \"{folder}\" --overwrite",), notes=notes.format(name=name))


EXPERIMENTS: Dict[str, Experiment] = {e.name: e for e in (
    Experiment("endoufm_scared", "EndoUFM, the paper's SCARED configuration (the final model of every table)"),
    Experiment("endoufm_hamlyn", "EndoUFM, the paper's Hamlyn configuration", dataset="hamlyn"),
    _released("endoufm_authors", "the EndoUFM authors' released depth_model.pth, evaluated as it is",
              source="endoufm_authors", notes=AUTHORS_RELEASED_NOTE),
    _released("af_sfmlearner", "AF-SfMLearner's released weights (ResNet-18 depth and pose nets, monodepth2 layout), "
              "evaluated as they are"),
    _released("iid_sfmlearner", "IID-SfMLearner's released weights (ResNet-18 depth net, monodepth2 layout), evaluated "
              "as they are"),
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
    Experiment("lora", "plain LoRA in the depth ViT and the SAM encoder (ref: alpha 1, s = 0.25)",
               overlay=_abl("lora")),
    Experiment("vera", "VeRA in the depth ViT and the SAM encoder (shared frozen A, B; trainable vectors)",
               overlay=_abl("vera")),
    Experiment("dvlora", "DV-LoRA in the depth ViT and the SAM encoder as the authors' trainer runs it (u, v never "
               "train; EndoDAC's 20,000-step switch: --dvlora_train_vectors true)", overlay=_abl("dvlora")),
    Experiment("init_uniform", "RVLoRA with a, b initialised uniform", overlay=_abl("init_uniform")),
    Experiment("init_kaiming_normal", "RVLoRA with a, b initialised Kaiming normal",
               overlay=_abl("init_kaiming_normal")),
    Experiment("targets_attn", "RVLoRA on the attention qkv only", overlay=_abl("targets_attn")),
    Experiment("targets_attn_mlp", "RVLoRA on attention qkv and the MLPs", overlay=_abl("targets_attn_mlp")),
    # Table IX: rank
    Experiment("rank2", "RVLoRA rank 2 in both ViTs (alpha = rank as the authors: s = 1)", overlay=_abl("rank2")),
    Experiment("rank8", "RVLoRA rank 8 in both ViTs (alpha = rank as the authors: s = 1)", overlay=_abl("rank8")),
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
                   Row("AF-SfMLearner", (0.060, 0.443, 4.964, 0.082, 0.973, 0.998, 1.000, 14.84, 14.84),
                       run="af_sfmlearner"),
                   Row("IID-SfMLearner", (0.058, 0.430, 4.808, 0.080, 0.972, 0.998, 0.999, 14.84, 14.84),
                       run="iid_sfmlearner"),
                   Row("MonoPCC", (0.053, 0.368, 4.616, 0.075, 0.981, 0.998, 1.000, None, None)),
                   Row("Depth Anything Model", (0.086, 0.927, 6.956, 0.112, 0.929, 0.993, 0.999, 97.50, 97.50),
                       run="depth_anything_zeroshot"),
                   Row("EndoDAC", (0.051, 0.355, 4.442, 0.073, 0.979, 0.998, 1.000, 99.09, 1.66)),
                   Row("Ours (EndoUFM)", OURS + (99.10, 1.67), run="endoufm_scared"),
                   Row("Ours, the authors' released weights", OURS + (99.10, 1.67), run="endoufm_authors"),
               ), notes="Total/Train. (M) of our rows come from scripts/count_params.py (eval/params.json). The row "
                        "\"Ours, the authors' released weights\" is not in the paper: it repeats the paper's "
                        "numbers for the checkpoint the authors released (experiment endoufm_authors)."),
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
        Row("AF-SfMLearner", (0.124, 2.233, 13.125, 0.155, 0.845, 0.985, 1.000), run="af_sfmlearner",
            result="depth_servct"),
        Row("IID-SfMLearner", (0.138, 1.762, 9.054, 0.166, 0.805, 0.988, 1.000), run="iid_sfmlearner",
            result="depth_servct"),
        Row("MonoPCC", (0.089, 1.141, 9.527, 0.113, 0.927, 0.999, 1.000)),
        Row("Depth Anything Model", (0.125, 2.984, 13.163, 0.145, 0.850, 0.970, 0.995), run="depth_anything_zeroshot",
            result="depth_servct"),
        Row("EndoDAC", (0.082, 1.088, 9.208, 0.109, 0.934, 0.998, 1.000)),
        Row("Ours (EndoUFM)", (0.072, 0.826, 8.098, 0.095, 0.962, 0.999, 1.000), run="endoufm_scared",
            result="depth_servct"),
        Row("Ours, the authors' released weights", (0.072, 0.826, 8.098, 0.095, 0.962, 0.999, 1.000),
            run="endoufm_authors", result="depth_servct"),
    )),
    PaperTable("endonerf", "V", "tabendonerf", "SCARED → EndoNeRF (zero-shot)", DEPTH_COLUMNS, (
        Row("Monodepth2", (0.223, 5.484, 19.417, 0.278, 0.543, 0.885, 0.993)),
        Row("AF-SfMLearner", (0.249, 6.898, 21.388, 0.308, 0.571, 0.815, 0.971), run="af_sfmlearner",
            result="depth_endonerf"),
        Row("IID-SfMLearner", (0.225, 5.760, 19.958, 0.286, 0.542, 0.881, 0.994), run="iid_sfmlearner",
            result="depth_endonerf"),
        Row("MonoPCC", (0.210, 5.070, 19.250, 0.274, 0.547, 0.891, 0.995)),
        Row("Depth Anything Model", (0.230, 5.669, 21.061, 0.266, 0.504, 0.923, 0.995), run="depth_anything_zeroshot",
            result="depth_endonerf"),
        Row("EndoDAC", (0.161, 3.017, 16.061, 0.203, 0.725, 0.974, 0.998)),
        Row("Ours (EndoUFM)", (0.163, 2.926, 15.818, 0.207, 0.728, 0.976, 0.997), run="endoufm_scared",
            result="depth_endonerf"),
        Row("Ours, the authors' released weights", (0.163, 2.926, 15.818, 0.207, 0.728, 0.976, 0.997),
            run="endoufm_authors", result="depth_endonerf"),
    )),
    PaperTable("ablation", "VI", "tabablation", "Ablation of the modules (SCARED)", DEPTH_COLUMNS, (
        Row("✗ ✗ ✗ · ✗ ✗ ✗ · ✗", (0.058, 0.430, 4.808, 0.080, 0.972, 0.998, 0.999), run="iid_sfmlearner"),
        Row("✓ ✗ ✗ · ✗ ✗ ✗ · ✗", (0.085, 0.915, 7.182, 0.116, 0.936, 0.991, 0.996), run="da_frozen_no_sam"),
        Row("✓ ✓ ✗ · ✗ ✗ ✗ · ✗", (0.052, 0.352, 4.363, 0.072, 0.979, 0.998, 1.000), run="da_rvlora_no_sam"),
        Row("✓ ✓ ✓ · ✗ ✗ ✗ · ✗", (0.051, 0.335, 4.305, 0.071, 0.982, 0.998, 1.000), run="da_full_no_sam"),
        Row("✓ ✓ ✓ · ✓ ✗ ✗ · ✗", (0.055, 0.383, 4.561, 0.077, 0.972, 0.998, 1.000), run="sam_frozen"),
        Row("✓ ✓ ✓ · ✓ ✓ ✗ · ✗", (0.051, 0.329, 4.199, 0.070, 0.981, 0.998, 1.000), run="no_mes"),
        Row("✓ ✓ ✓ · ✓ ✓ ✓ · ✗", (0.055, 0.414, 4.742, 0.077, 0.975, 0.997, 1.000), run="sam_res_dsc"),
        Row("✓ ✓ ✓ · ✓ ✓ ✗ · ✓", OURS, run="endoufm_scared"),
    ), label_header=SAM_MODULES,
        notes="Row 1 (no foundation model at all) is IID-SfMLearner (its numbers equal Table II's IID row): a "
              "ResNet depth and decomposition network whose decomposition half this code does not contain; the "
              "row evaluates IID-SfMLearner's released weights (experiment iid_sfmlearner)."),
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
              "types (LoRA, VeRA, DV-LoRA) and the a, b initialisations change the SAM encoder's adapters too, as "
              "the authors' one --lora_type drives both (--adapter_init is shared); the adapted layers (attention "
              "/ MLP) change in the depth ViT only (the SAM branch adapts mlp.lin1/lin2 of its last 3 blocks)."),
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
        Row("AF-SfMLearner", (0.0440, 0.0558, 0.0544), run="af_sfmlearner", result="pose_sequence1"),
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


# The Discussion's scale-robustness study (Fig. ``figtsne``; scripts/scale_robustness.py, module
# ``scale_robustness``): how each frame's variants are made, and at which scales (floats in (0, 1], not
# training's integer output ``--scales``).
VARIANT_MODES: Tuple[str, ...] = ("resize", "crop")
DEFAULT_VARIANT_SCALES: Tuple[float, ...] = (0.5, 0.625, 0.75, 0.875)
