"""Every option of EndoUFM, defined once, in named groups (``GROUPS``), and the groups each command shows.

Each entry point composes the groups it needs (``TRAIN_GROUPS`` for ``train.py``, ``count_params.py`` and the
benchmarks, ``EVAL_DEPTH_GROUPS``, ``EVAL_POSE_GROUPS``, ``MASK_GROUPS``) plus its own command group; its
``--help`` lists exactly those (docs/architecture.md, "Options and command lines").
"""

from __future__ import annotations

import argparse
from typing import Callable, Dict

__all__ = ["parse_bool", "checkpoint_path", "GROUPS", "TRAIN_GROUPS", "EVAL_DEPTH_GROUPS", "EVAL_POSE_GROUPS", "MASK_GROUPS"]


def parse_bool(text: str) -> bool:
    """An option's boolean value: true/false, yes/no, 1/0, on/off (any case); a bool stays as it is."""
    if isinstance(text, bool):
        return text
    low = str(text).strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def checkpoint_path(text: str):
    """A ``*_ckpt`` option's value: a file path, or ``none`` (any case) / an empty string for no file (random
    weights), so a command line can take back a checkpoint a config names."""
    if text is None or str(text).strip().lower() in ("", "none"):
        return None
    return str(text)


# --------------------------------------------------------------------------------------------------
# option groups
# --------------------------------------------------------------------------------------------------


def add_general_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("general")
    g.add_argument("--config", type=str, action="append", default=None,
                   help="YAML file of option values (keys = option names); may be given several times (later "
                        "files override earlier ones, e.g. a paper config then an ablation overlay); "
                        "command-line options override them all")
    g.add_argument("--seed", type=int, default=314, help="random seed (ref: 314)")
    g.add_argument("--device", type=str, default="auto",
                   help="'auto' (cuda if available, else cpu), 'cpu', 'cuda' or 'cuda:N'")
    g.add_argument("--num_threads", type=int, default=0,
                   help="torch CPU threads (0 = leave torch's default)")
    g.add_argument("--debug", action="store_true",
                   help="show the full traceback of an error instead of the one-line 'error: ...' message "
                        "(also: environment variable ENDOUFM_DEBUG=1)")


def add_data_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--data_path", type=str, default=None, help="root folder of the dataset")
    g.add_argument("--dataset", type=str, default="scared",
                   choices=["scared", "hamlyn", "servct", "endonerf"],
                   help="dataset the split lines refer to")
    g.add_argument("--layout", type=str, default="af",
                   help="SCARED frame layout: a preset (af, iid, endoufm, endodac) or a path template with "
                        "{folder}, {frame} (split frame number), {frame0} (frame-1), {side}, {ext}, e.g. "
                        "'{folder}/image_02/data/{frame:010d}{ext}'")
    g.add_argument("--eval_split", type=str, default="endovis",
                   help="evaluation split: a name under splits/, a folder holding test_files.txt, or a split file")
    g.add_argument("--img_ext", type=str, default=".png", help="image file extension of the frames")
    g.add_argument("--height", type=int, default=256, help="input height (multiple of 16)")
    g.add_argument("--width", type=int, default=320, help="input width (multiple of 16)")
    g.add_argument("--num_workers", type=int, default=4, help="data-loading worker processes")
    g.add_argument("--hamlyn_crop", type=str, default="auto",
                   help="Hamlyn column crop: 'auto' (180:590 for sequences > 13, as EndoDAC), 'none' or 'x0:x1'")
    g.add_argument("--hamlyn_intrinsics", type=str, default="file", choices=["file", "ref"],
                   help="Hamlyn K: each sequence's intrinsics.txt, or the authors' single K for 288x256")
    g.add_argument("--endonerf_depth_scaling", type=str, default="max150", choices=["max150", "raw"],
                   help="EndoNeRF GT depth: rescaled to max 150 per frame (the authors) or as stored")
    g.add_argument("--endonerf_mask_tools", type=parse_bool, default=False,
                   help="EndoNeRF: exclude tool pixels (masks/) from the evaluation (the authors keep them)")
    g.add_argument("--servct_view", type=str, default="left", choices=["left", "right"],
                   help="SERV-CT view of --eval_split all: left (Left_rectified + DepthL) or right "
                        "(Right_rectified + DepthR, the authors' evaluation)")
    g.add_argument("--flip_cx", type=parse_bool, default=True,
                   help="mirror the principal point (cx -> 1 - cx) of a horizontally flipped training sample "
                        "(false: K unchanged on flip, as the authors' loaders; the same when cx = 0.5)")


def add_training_data_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("training data")
    g.add_argument("--split", type=str, default="endovis",
                   help="training split: a name under splits/ or a folder holding train_files.txt and val_files.txt")
    g.add_argument("--frame_ids", type=int, nargs="+", default=[0, -1, 1],
                   help="frames of a sample, target first (ref: 0 -1 1)")
    g.add_argument("--mask_dir", type=str, default=None,
                   help="folder of SAM label maps (scripts/generate_masks.py); default: <data_path>/sam_masks")


def add_backbone_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Depth Anything backbone")
    g.add_argument("--depth_encoder", type=str, default="vitb", choices=["vits", "vitb", "vitl", "tiny", "standin"],
                   help="DINOv2 ViT size of the Depth Anything depth network ('tiny' = test-size model, 'standin' = the "
                        "shipped stand-in's size, docs/standin.md)")
    g.add_argument("--depth_anything_version", type=str, default="v1", choices=["v1", "v2"],
                   help="v1 taps the last 4 blocks, v2 the blocks its checkpoints expect (2,5,8,11 for S/B)")
    g.add_argument("--depth_anything_ckpt", type=checkpoint_path, default=None,
                   help="official Depth Anything V1/V2 checkpoint (.pth); none = random weights")


def add_depth_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("depth network")
    g.add_argument("--depth_net", type=str, default="depth_anything", choices=["depth_anything", "resnet18"],
                   help="depth network: depth_anything (EndoUFM's ViT + adapters + Res-DSC + DPT) or resnet18 "
                        "(monodepth2's ResnetEncoder(18) + DepthDecoder, as AF-/IID-SfMLearner; the depth-network "
                        "options of the ViT do not apply to it)")
    g.add_argument("--depth_resnet_ckpt", type=checkpoint_path, default=None,
                   help="--depth_net resnet18: torchvision ImageNet resnet18-*.pth for its encoder; none = random")
    g.add_argument("--resnet_input_norm", type=str, default="monodepth2", choices=["monodepth2", "none"],
                   help="--depth_net resnet18: input normalisation of its encoder: monodepth2 "
                        "((x - 0.45) / 0.225, monodepth2's ResnetEncoder) or none ([0, 1] input)")
    g.add_argument("--depth_adapter", type=str, default="rvlora",
                   choices=["rvlora", "lora", "vera", "dvlora", "none"], help="adapter of the depth ViT")
    g.add_argument("--adapter_rank", type=int, default=4, help="adapter rank r (depth ViT)")
    g.add_argument("--adapter_alpha", type=float, default=4.0,
                   help="adapter scale numerator: s = alpha / r (ref RVLoRA / DV-LoRA: alpha = r, s = 1 at every "
                        "rank; ref LoRA: 1 at r 4)")
    g.add_argument("--adapter_targets", type=str, default="mlp", choices=["mlp", "attn", "attn_mlp"],
                   help="linear layers adapted in every ViT block: mlp (fc1, fc2), attn (qkv) or both")
    g.add_argument("--res_dsc_blocks", type=int, nargs="*", default=[2, 5, 8, 11],
                   help="0-based ViT blocks followed by a Res-DSC module (none: empty list)")
    g.add_argument("--depth_imagenet_normalize", type=parse_bool, default=False,
                   help="normalise the depth net's input with ImageNet mean/std as Depth Anything was trained "
                        "(ref: false, [0,1] input)")
    g.add_argument("--min_depth", type=float, default=0.1, help="disparity-to-depth minimum depth")
    g.add_argument("--max_depth", type=float, default=150.0, help="disparity-to-depth maximum depth")
    g.add_argument("--disp_head_padding", type=str, default="zeros", choices=["zeros", "reflect"],
                   help="padding of the disparity heads' 3x3 convs: zeros (ref, as Depth Anything's output convs) "
                        "or reflect (monodepth2's decoder; no 1-3 px line along the image border, "
                        "docs/training.md)")
    g.add_argument("--disp_heads_init", type=str, default="random", choices=["random", "depth_anything"],
                   help="how the four disparity heads start: random (the paper and the authors' code: new heads) or "
                        "depth_anything (each a copy of --depth_anything_ckpt's relative head, output_conv1/2, "
                        "which has the heads' shapes; docs/paper_vs_code.md)")


def add_finetuning_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("what trains (adapter initialisation, fine-tuning)")
    g.add_argument("--adapter_init", type=str, default="kaiming_uniform",
                   choices=["kaiming_uniform", "kaiming_normal", "uniform"],
                   help="initialisation of the a/b (u/v) vectors of RVLoRA / DV-LoRA")
    g.add_argument("--dvlora_warmup_steps", type=int, default=20000,
                   help="DV-LoRA: steps training A,B before they freeze and u,v train (EndoDAC: 20000)")
    g.add_argument("--dvlora_train_vectors", type=parse_bool, default=True,
                   help="DV-LoRA: switch to training u, v after --dvlora_warmup_steps (EndoDAC's paper); false: "
                        "A, B train throughout and u, v never train, as the EndoUFM authors' trainer runs it")
    g.add_argument("--train_dpt", type=parse_bool, default=False,
                   help="train the DPT reassemble/fusion layers (ref: false, frozen)")
    g.add_argument("--train_depth_encoder", type=parse_bool, default=False,
                   help="train every weight of the depth ViT as well (full fine-tuning; ref: false, frozen "
                        "except the adapters' own tensors)")


def add_decomposition_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("decomposition network")
    g.add_argument("--decomp_encoder", type=str, default="sam_vit_b", choices=["sam_vit_b", "tiny", "standin"],
                   help="SAM image encoder of the decomposition network ('tiny' = test-size model, 'standin' = the "
                        "shipped stand-in's size, docs/standin.md)")
    g.add_argument("--medsam_ckpt", type=checkpoint_path, default=None,
                   help="MedSAM (medsam_vit_b.pth) or SAM ViT-B checkpoint; none = random weights")
    g.add_argument("--decomp_adapter", type=str, default="rvlora",
                   choices=["rvlora", "lora", "vera", "dvlora", "none"], help="adapter of the SAM encoder")
    g.add_argument("--decomp_adapter_rank", type=int, default=4, help="adapter rank of the SAM encoder")
    g.add_argument("--decomp_adapter_alpha", type=float, default=4.0, help="SAM adapter alpha (s = alpha / r)")
    g.add_argument("--decomp_adapter_blocks", type=int, default=3,
                   help="number of last SAM blocks whose mlp.lin1/lin2 are adapted (ref: 3 = blocks 9,10,11)")
    g.add_argument("--decomp_res_dsc_blocks", type=int, nargs="*", default=[],
                   help="SAM blocks followed by Res-DSC (paper ablation; ref: none)")
    g.add_argument("--decomp_decoder_train", type=str, default="heads", choices=["heads", "all"],
                   help="'heads' (ref: reassemble/fusion random and frozen) or 'all'")
    g.add_argument("--decomp_input_resize", type=str, default="reference", choices=["reference", "direct"],
                   help="'reference': H x W -> depth-net size (H/16*14 x W/16*14) -> sam_input_size as the "
                        "authors' code; 'direct': one resize to sam_input_size as the paper describes")
    g.add_argument("--sam_input_size", type=int, nargs=2, default=[1024, 1024], metavar=("H", "W"),
                   help="SAM encoder input size (ref 1024 1024; e.g. 512 640 for the fast mode)")
    g.add_argument("--sam_attention", type=str, default="auto",
                   choices=["auto", "blocked", "fused", "flex", "plain"],
                   help="SAM attention kernel of the --optimized path (same math): auto = blocked on the CPU, "
                        "fused on CUDA; flex = FlexAttention (compiled; its backward is CUDA-only, so training "
                        "with it on the CPU is refused); plain = SAM's own")


def add_pose_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("pose network")
    g.add_argument("--pose_ckpt", type=checkpoint_path, default=None,
                   help="the pose network's pretrained file: a torchvision ImageNet resnet18-*.pth (the encoder, as "
                        "the paper) or a whole pose network in the weights_N/pose.pth layout (encoder and decoder; "
                        "e.g. the stand-in pretrained/standin_pose_tiny.pth, docs/standin.md); none = random weights")
    g.add_argument("--train_pose", type=parse_bool, default=True,
                   help="train the pose network (the paper); false = frozen: no parameter trains and it stays in "
                        "evaluation mode (configs/tiny_standin.yaml with the pose stand-in, docs/paper_vs_code.md)")
    g.add_argument("--pose_encoder", type=str, default="resnet18", choices=["resnet18", "tiny"],
                   help="pose encoder ('tiny' = test-size model)")
    g.add_argument("--pose_input_norm", type=str, default="none", choices=["none", "monodepth2"],
                   help="input normalisation of the pose encoder: none ([0, 1], IID-SfMLearner / EndoUFM) or "
                        "monodepth2 ((x - 0.45) / 0.225, monodepth2's ResnetEncoder)")
    g.add_argument("--pose_output_scale", type=float, default=0.001,
                   help="factor on the pose decoder's outputs: 0.001 (IID-/AF-SfMLearner, EndoUFM's code: SCARED's "
                        "slow camera) or 0.01 (monodepth2); it sets the initial translation per frame against the "
                        "depth range, docs/training.md 'The translation the pose net starts with'")
    g.add_argument("--pose_rotation", type=str, default="predicted", choices=["predicted", "none"],
                   help="the motion's rotation: predicted (the paper: the decoder's axis-angle) or none (the "
                        "predicted translation alone; for a frozen pose stand-in whose rotation does not transfer, "
                        "docs/training.md 'The pose stand-in's rotation on the lit scene')")


def add_loss_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("losses")
    g.add_argument("--scales", type=int, nargs="+", default=[0, 1, 2, 3], help="output scales used in the loss")
    g.add_argument("--lambda_ms", type=float, default=1.0, help="weight of L_ms (image synthesis)")
    g.add_argument("--lambda_a", type=float, default=0.2, help="weight of L_a (reflectance alignment)")
    g.add_argument("--lambda_ds", type=float, default=0.2, help="weight of L_ds (decomposition reconstruction)")
    g.add_argument("--lambda_mes", type=float, default=0.003,
                   help="weight of L_mes (mask-guided smoothness; 0 disables it and no masks are loaded)")
    g.add_argument("--mes_variant", type=str, default="reference", choices=["reference", "paper"],
                   help="L_mes as the authors' code computes it, or the paper's no-smoothing-across-regions")
    g.add_argument("--mes_scale_by_num_scales", type=parse_bool, default=True,
                   help="divide L_mes by the number of scales as ref does (effective 0.00075 at 0.003)")
    g.add_argument("--mes_min_pixels", type=int, default=10, help="L_mes ignores regions smaller than this")
    g.add_argument("--mask_perturbation", type=str, default="none", choices=["none", "online"],
                   help="'online': degrade the target's SAM label maps of every training batch before L_mes, as the "
                        "authors' Table XIII (p 0.8 dilation/erosion with an odd 3..15 kernel, p 0.5 one to three "
                        "10..29 px blocks of new ids; one draw per batch from --seed and the step); 'none': as "
                        "loaded")
    g.add_argument("--ssim_weight", type=float, default=0.85, help="SSIM share of the photometric error")
    g.add_argument("--loss_variant", type=str, default="endoufm", choices=["endoufm", "monodepth2"],
                   help="'endoufm': the paper's losses (decomposition, Phi_L synthesis, L_a, L_ds, L_mes); "
                        "'monodepth2': the plain photometric control on the raw frames (per-pixel minimum "
                        "reprojection, auto-masking, SSIM+L1, smoothness --disparity_smoothness / 2^s); the "
                        "decomposition and adjustment nets are not run (docs/training.md)")
    g.add_argument("--detach_adjust_input", type=parse_bool, default=False,
                   help="detach Phi_L's input |I_0 - warp(I_f)|*M from the depth and pose, so the geometry "
                        "learns only through the warped R, S and not through the error map Phi_L cancels "
                        "(ref: false)")
    g.add_argument("--automask", type=parse_bool, default=True,
                   help="--loss_variant monodepth2: monodepth2's auto-masking (a pixel whose unwarped source "
                        "matches better than every reprojection takes the identity error; false: plain "
                        "minimum reprojection)")
    g.add_argument("--disparity_smoothness", type=float, default=1e-3,
                   help="--loss_variant monodepth2: weight of the mean-normalised edge-aware smoothness "
                        "(monodepth2: 1e-3, divided by 2^s at scale s)")
    g.add_argument("--lambda_gc", type=float, default=0.0,
                   help="weight of SC-SfMLearner's depth-consistency loss |z(T*X_0) - D_f'| / (z + D_f') between "
                        "the target's depth moved into each source and the depth predicted on that source "
                        "(scale 0; either --loss_variant; runs the depth net on the sources too; not in the "
                        "paper, ref: 0 = off; docs/training.md)")
    g.add_argument("--gc_start_epoch", type=int, default=0,
                   help="--lambda_gc applies from this epoch on (0-based; before it the term is off): a flat "
                        "depth map is perfectly consistent, so from the first step the term can keep the depth "
                        "from forming (docs/training.md)")


def add_training_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("training")
    g.add_argument("--log_dir", type=str, default="runs", help="folder of run folders")
    g.add_argument("--model_name", type=str, default="endoufm", help="run folder name under --log_dir")
    g.add_argument("--batch_size", type=int, default=8, help="global batch size (split across DDP processes)")
    g.add_argument("--learning_rate", type=float, default=1e-4, help="Adam learning rate")
    g.add_argument("--num_epochs", type=int, default=30, help="training epochs")
    g.add_argument("--lr_milestones", type=int, nargs="*", default=[10],
                   help="epochs after which the learning rate is multiplied by --scheduler_gamma (MultiStepLR, "
                        "stepped at each epoch end; ref: 10 = one decay, lr 1e-4 for epochs 0-9 and 1e-5 for "
                        "10-29); a periodic decay is listed explicitly, e.g. 10 20; none: a constant rate")
    g.add_argument("--scheduler_gamma", type=float, default=0.1, help="MultiStepLR factor")
    g.add_argument("--max_steps", type=int, default=0, help="stop after this many optimiser steps (0 = no limit)")
    g.add_argument("--log_frequency", type=int, default=200, help="steps between TensorBoard logs")
    g.add_argument("--save_frequency", type=int, default=1, help="epochs between weights_N folders")
    g.add_argument("--save_every_steps", type=int, default=0,
                   help="also refresh models/weights_last (with the data position) every N optimiser steps inside "
                        "an epoch, so that a SIGKILL loses at most N steps (0: at epoch ends only; SIGTERM and "
                        "SIGINT always save at the step they arrive)")
    g.add_argument("--snapshot_every_steps", type=int, default=0,
                   help="also keep models/step_<N> (a complete weights folder, as weights_N) every N optimiser "
                        "steps, and models/step_0 (the initialisation) at the start of a run, never pruned: the learning "
                        "curve inside an epoch, e.g. of a run shorter than one (benchmarks/step_trajectory.py "
                        "evaluates them; 0: none)")
    g.add_argument("--keep_last_n", type=int, default=0,
                   help="keep only the newest N weights_N folders (0: all); the one models/best.json names is "
                        "never deleted, nor weights_last")
    g.add_argument("--selection_metric", type=str, default="auto",
                   choices=["auto", "abs_rel", "photometric_consistency", "photometric", "depth_consistency",
                            "val_loss"],
                   help="model selection (models/best.json) on the val split: 'abs_rel' (median-scaled, needs "
                        "val depth GT); 'photometric' (the raw frames' minimum reprojection error under the "
                        "predicted depth and poses, no decomposition / Phi_L); 'depth_consistency' (the "
                        "--lambda_gc term: the target's depth moved into each source vs the depth predicted "
                        "there; a flat map scores well); 'photometric_consistency' (their sum); 'val_loss' (the "
                        "training objective); 'auto' = abs_rel when the val split has depth GT, else "
                        "photometric_consistency (docs/training.md)")
    g.add_argument("--load_weights_folder", type=str, default=None,
                   help="weights_N folder to initialise the networks from (fine-tuning); a converted folder "
                        "(scripts/convert_checkpoint.py) may hold only some networks: the others are built as "
                        "without it")
    g.add_argument("--require_pretrained", type=parse_bool, default=False,
                   help="refuse to train when a pretrained-checkpoint option of a network is missing "
                        "(--depth_anything_ckpt / --depth_resnet_ckpt, --medsam_ckpt, --pose_ckpt), as the "
                        "authors' code always loads them; the paper configs set it")
    g.add_argument("--random_init", type=str, nargs="*", default=[],
                   choices=["depth", "decomposition", "pose", "all"],
                   help="networks that start from random weights on purpose under --require_pretrained "
                        "(e.g. decomposition for the no-SAM ablations; all = every one)")
    g.add_argument("--resume", type=str, nargs="?", const="last", default=None,
                   help="continue a run: a weights_N or step_S folder, or no value for <run>/models/weights_last")
    g.add_argument("--overwrite", action="store_true",
                   help="start afresh in an existing run folder: delete its contents first (without it, a run "
                        "folder that holds a run is refused unless --resume)")
    g.add_argument("--save_trainable_only", type=parse_bool, default=False,
                   help="checkpoints leave out the frozen tensors the pretrained files provide (rebuilt from "
                        "them on load) and hold every other tensor (trained, frozen random, statistics)")
    g.add_argument("--skip_nonfinite", action="store_true",
                   help="skip a step with a non-finite loss instead of stopping the run")
    g.add_argument("--amp", action="store_true",
                   help="bf16 autocast of the networks on every device (CUDA, and the CPU); losses and geometry "
                        "stay fp32")
    g.add_argument("--sync_bn", type=parse_bool, default=True,
                   help="DDP: the pose net's BatchNorm normalises with the global batch's statistics, so N "
                        "processes compute what one process would (SyncBatchNorm on CUDA, GlobalBatchNorm2d on "
                        "CPU/gloo); false: per-process statistics")
    g.add_argument("--checkpoint_sam", action="store_true",
                   help="activation checkpointing of the trainable SAM blocks")
    g.add_argument("--optimized", type=parse_bool, default=True,
                   help="exact-math speed-ups: fused DINOv2 attention, SAM attention without N×N bias tensors "
                        "(blocked kernel on CPU, augmented q/k on CUDA), no SAM neck, MLP activation recompute "
                        "in the SAM blocks, channels-last Res-DSC; false = the authors' execution (same outputs)")
    g.add_argument("--compile", type=parse_bool, default=False,
                   help="torch.compile every network (in place: the same parameters and checkpoints; the first "
                        "steps compile); the blocked SAM attention runs outside the compiled graphs")
    g.add_argument("--compile_backend", type=str, default="inductor",
                   help="torch.compile backend of --compile: inductor (generated kernels), aot_eager (traced "
                        "forward and backward graphs run by eager kernels: quick to compile, for checks)")


def add_eval_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("evaluation")
    g.add_argument("--eval_min_depth", type=float, default=None,
                   help="minimum valid GT depth (default per dataset: 1e-3 SCARED, 1 Hamlyn/SERV-CT)")
    g.add_argument("--eval_max_depth", type=float, default=None,
                   help="maximum valid GT depth (default per dataset: 150 SCARED/Hamlyn, 180 SERV-CT)")
    g.add_argument("--disable_median_scaling", action="store_true", help="evaluate without median scaling")


GROUPS: Dict[str, Callable[[argparse.ArgumentParser], None]] = {
    "general": add_general_options,
    "data": add_data_options,
    "train_data": add_training_data_options,
    "backbone": add_backbone_options,
    "depth": add_depth_options,
    "finetuning": add_finetuning_options,
    "decomposition": add_decomposition_options,
    "pose": add_pose_options,
    "loss": add_loss_options,
    "training": add_training_options,
    "eval": add_eval_options,
}

# the groups each entry point shows (its --help lists exactly these, plus its own script group)
TRAIN_GROUPS = ("general", "data", "train_data", "backbone", "depth", "finetuning", "decomposition", "pose", "loss",
                "training")
EVAL_DEPTH_GROUPS = ("general", "data", "backbone", "eval")  # backbone: the zero-shot baseline's model
EVAL_POSE_GROUPS = ("general", "data")
MASK_GROUPS = ("general", "data", "train_data")  # scripts/generate_masks.py: the frames of the training split
