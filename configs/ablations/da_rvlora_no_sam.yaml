# Table VI row 3 (tabablation): Depth Anything pre-trained + RVLoRA, no Res-DSC, no MedSAM, no L_mes.
# Paper: Abs Rel 0.052, Sq Rel 0.352, RMSE 4.363, RMSE log 0.072, d1 0.979, d2 0.998, d3 1.000.
# "No MedSAM" approximated as in da_frozen_no_sam.yaml (train command without --medsam_ckpt).
res_dsc_blocks: []
decomp_adapter: none
decomp_decoder_train: all
lambda_mes: 0.0
random_init: [decomposition]  # the random SAM ViT-B is on purpose (the paper configs require pretrained files)
