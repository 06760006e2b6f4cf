# Table VI row 2 (tabablation): Depth Anything pre-trained but NOT adapted (no RVLoRA, no Res-DSC: ViT and
# DPT reassemble/fusion frozen, the four disparity heads train), no MedSAM, no L_mes.
# Paper: Abs Rel 0.085, Sq Rel 0.915, RMSE 7.182, RMSE log 0.116, d1 0.936, d2 0.991, d3 0.996.
# "No MedSAM" is approximated (this architecture has no ResNet decomposition net): the train command leaves
# --medsam_ckpt out (random SAM ViT-B), no SAM adapter, decoder fully trained. Commands: docs/experiments.md.
depth_adapter: none
res_dsc_blocks: []
decomp_adapter: none
decomp_decoder_train: all
lambda_mes: 0.0
random_init: [decomposition]  # the random SAM ViT-B is on purpose (the paper configs require pretrained files)
