# EndoUFM on SCARED, the paper's settings (REFERENCE §2-6; the authors' code where it differs from the text,
# see docs/paper_vs_code.md). Point --data_path at your SCARED folder and the three *_ckpt options at the
# pretrained files (Depth Anything V1 ViT-B, MedSAM ViT-B, torchvision ResNet-18): training refuses to start
# without them (require_pretrained; the authors' code always loads them) unless --random_init names the networks
# meant to start random. Batch 8 as the paper text (the authors' default is 4): docs/paper_vs_code.md.
dataset: scared
layout: af
split: endovis
eval_split: endovis
height: 256
width: 320
frame_ids: [0, -1, 1]
scales: [0, 1, 2, 3]
depth_encoder: vitb
depth_anything_version: v1
depth_adapter: rvlora
adapter_rank: 4
adapter_alpha: 4.0
adapter_init: kaiming_uniform
adapter_targets: mlp
res_dsc_blocks: [2, 5, 8, 11]
train_dpt: false
decomp_encoder: sam_vit_b
decomp_adapter: rvlora
decomp_adapter_rank: 4
decomp_adapter_alpha: 4.0
decomp_adapter_blocks: 3
decomp_res_dsc_blocks: []
decomp_decoder_train: heads
sam_input_size: [1024, 1024]
pose_encoder: resnet18
lambda_ms: 1.0
lambda_a: 0.2
lambda_ds: 0.2
lambda_mes: 0.003
mes_variant: reference
batch_size: 8
learning_rate: 1.0e-4
num_epochs: 30
lr_milestones: [10]
scheduler_gamma: 0.1
seed: 314
require_pretrained: true
flip_cx: false  # the authors leave K unchanged on flip (cx = 0.5 on SCARED: the same)
min_depth: 0.1
max_depth: 150.0
# checkpoints: weights_N without the frozen pretrained tensors (rebuilt from the *_ckpt files named; nothing is
# left out without them); docs/training.md, "Checkpoints and disk use"
save_trainable_only: true
