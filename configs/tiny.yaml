# Tiny random-weight models on the same code paths as the paper configs: for the tests and the demo
# (README's first command). Runs on 2 CPU cores.
dataset: scared
layout: af
height: 128
width: 160
frame_ids: [0, -1, 1]
scales: [0, 1, 2, 3]
depth_encoder: tiny
depth_adapter: rvlora
adapter_rank: 4
adapter_alpha: 4.0
adapter_targets: mlp
res_dsc_blocks: [1, 3]
decomp_encoder: tiny
decomp_adapter: rvlora
decomp_adapter_rank: 4
decomp_adapter_blocks: 2
decomp_decoder_train: heads
sam_input_size: [128, 160]
pose_encoder: tiny
lambda_mes: 0.003
batch_size: 4
learning_rate: 1.0e-3
num_epochs: 2
lr_milestones: [10]
num_workers: 0
log_frequency: 50
seed: 314
