# Table VI row 6 and Table XIII "w/o lambda_mes": the full model without the mask-guided smoothness loss
# (no SAM masks are loaded).
# Paper: Abs Rel 0.051, Sq Rel 0.329, RMSE 4.199, RMSE log 0.070, d1 0.981, d2 0.998, d3 1.000.
lambda_mes: 0.0
