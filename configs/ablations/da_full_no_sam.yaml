# Table VI row 4 (tabablation): Depth Anything pre-trained + RVLoRA + Res-DSC, no MedSAM, no L_mes.
# Paper: Abs Rel 0.051, Sq Rel 0.335, RMSE 4.305, RMSE log 0.071, d1 0.982, d2 0.998, d3 1.000.
# "No MedSAM" approximated as in da_frozen_no_sam.yaml (train command without --medsam_ckpt).
decomp_adapter: none
decomp_decoder_train: all
lambda_mes: 0.0
random_init: [decomposition]  # the random SAM ViT-B is on purpose (the paper configs require pretrained files)
