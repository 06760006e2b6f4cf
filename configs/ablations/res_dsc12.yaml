# Table X, 12 Res-DSC "after all 12 transformer blocks" (tabresdscablation).
# Paper: Abs Rel 0.053, Sq Rel 0.366, RMSE 4.394, RMSE log 0.075, d1 0.970, d2 0.998, d3 1.000.
res_dsc_blocks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]
