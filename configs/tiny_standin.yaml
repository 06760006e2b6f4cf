# The paper's regime in miniature (docs/standin.md): the shipped stand-in foundation models (pretrained/, made by
# scripts/pretrain_standin.py on a source domain unlike the targets), frozen, adapted as the paper adapts Depth
# Anything and MedSAM. Runs on 2 CPU cores: the demo (python scripts/demo.py) trains this file.
# Paths of *_ckpt options are relative to the repository root (looked up from this file's folder upwards).
dataset: scared
layout: af
height: 128
width: 160
frame_ids: [0, -1, 1]
scales: [0, 1, 2, 3]
# depth: the Depth Anything stand-in (6-block ViT, DPT), frozen; RVLoRA on the MLPs, Res-DSC after every third
# block (the paper's 2, 5, 8, 11 of 12), four new disparity heads: what trains (paper §III-A)
depth_encoder: standin
depth_anything_version: v1
depth_anything_ckpt: pretrained/standin_depth_anything_vit_standin.pth
depth_adapter: rvlora
adapter_rank: 4
adapter_alpha: 4.0
adapter_init: kaiming_uniform
adapter_targets: mlp
res_dsc_blocks: [2, 5]
train_dpt: false
train_depth_encoder: false
disp_head_padding: reflect
# the input the stand-ins were pretrained on (Depth Anything's ImageNet mean/std); the authors' code feeds [0, 1]
# (docs/paper_vs_code.md; with [0, 1] the lit scene's fine-tune stays flat: docs/standin.md)
depth_imagenet_normalize: true
# decomposition: the MedSAM stand-in, frozen; RVLoRA on the last 2 of its 6 blocks (the paper: 3 of 12), the
# authors' decoder (reassemble/fusion random and frozen, the two heads train)
decomp_encoder: standin
medsam_ckpt: pretrained/standin_medsam_vit_standin.pth
decomp_adapter: rvlora
decomp_adapter_rank: 4
decomp_adapter_alpha: 4.0
decomp_adapter_blocks: 2
decomp_res_dsc_blocks: []
decomp_decoder_train: heads
sam_input_size: [128, 160]
# pose: the test-size ResNet, the whole pose net pretrained on source-domain pairs (the pose stand-in, made by
# scripts/pretrain_pose_standin.py) and frozen: the paper trains its pose net from ImageNet's ResNet-18, and
# trained here it stops reading the motion within the demo's steps (docs/paper_vs_code.md, docs/standin.md);
# --train_pose true trains it. Its output factor monodepth2's 0.01, not the authors' 0.001 (matched to SCARED's
# slow camera): the rendered cameras move ~10x farther per frame (docs/paper_vs_code.md, docs/training.md)
pose_encoder: tiny
pose_ckpt: pretrained/standin_pose_tiny.pth
train_pose: false
pose_output_scale: 0.01
# the motion is the pose stand-in's translation alone: its rotation does not transfer (held-out on the source
# domain 1.06 deg of error against 1.17 for none; on the lit scene a yaw the camera does not make, which sends the
# depth far), so --pose_rotation none (the paper: predicted; docs/paper_vs_code.md, docs/training.md 'The pose
# stand-in's rotation on the lit scene')
pose_rotation: none
# the paper's loss weights, L_mes on (SLIC label maps stand in for SAM's automatic masks in the demo)
lambda_ms: 1.0
lambda_a: 0.2
lambda_ds: 0.2
lambda_mes: 0.003
mes_variant: reference
# the paper's schedule shape (Adam, x0.1 after the first third), scaled to a few hundred steps at batch 4:
# lr 10x the paper's 1e-4 (docs/standin.md)
batch_size: 4
learning_rate: 1.0e-3
num_epochs: 6
lr_milestones: [2]
scheduler_gamma: 0.1
num_workers: 0
log_frequency: 50
seed: 314
