# Table XI lambda_mes = 0.001 (tabmasklossweight). As in the final model, the authors' code divides L_mes by
# the 4 scales (mes_scale_by_num_scales): effective 0.00025.
# Paper: Abs Rel 0.051, Sq Rel 0.326, RMSE 4.198, RMSE log 0.070, d1 0.977, d2 0.999, d3 1.000.
lambda_mes: 0.001
