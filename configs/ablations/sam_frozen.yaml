# Table VI row 5 (tabablation): + MedSAM pre-trained but NOT adapted (no RVLoRA in the SAM encoder; the
# decoder heads train as in the final model), no L_mes.
# Paper: Abs Rel 0.055, Sq Rel 0.383, RMSE 4.561, RMSE log 0.077, d1 0.972, d2 0.998, d3 1.000.
decomp_adapter: none
lambda_mes: 0.0
