# Table VI row 7 (tabablation): Res-DSC in the SAM branch as well, no L_mes (the paper: worse, so not in the
# final model). The paper does not say which SAM blocks; this mirrors the depth branch (0-based 2, 5, 8, 11).
# Paper: Abs Rel 0.055, Sq Rel 0.414, RMSE 4.742, RMSE log 0.077, d1 0.975, d2 0.997, d3 1.000.
decomp_res_dsc_blocks: [2, 5, 8, 11]
lambda_mes: 0.0
