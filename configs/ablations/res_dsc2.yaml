# Table X, 2 Res-DSC "after the 6th and 12th transformer blocks" (tabresdscablation) = 0-based 5, 11.
# Paper: Abs Rel 0.056, Sq Rel 0.386, RMSE 4.582, RMSE log 0.077, d1 0.975, d2 0.997, d3 1.000.
res_dsc_blocks: [5, 11]
