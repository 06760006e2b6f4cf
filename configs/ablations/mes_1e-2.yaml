# Table XI lambda_mes = 0.01 (tabmasklossweight); effective 0.0025 (divided by the 4 scales as in ref).
# Paper: Abs Rel 0.050, Sq Rel 0.330, RMSE 4.223, RMSE log 0.070, d1 0.981, d2 0.998, d3 1.000.
lambda_mes: 0.01
