# Table IX rank 2 (tabrankablation). adapter_alpha stays 4 (s = alpha / r = 2), the LoRA convention of a
# fixed alpha; the paper does not say.
# Paper: Abs Rel 0.060, Sq Rel 0.503, RMSE 5.248, RMSE log 0.085, d1 0.968, d2 0.995, d3 0.999.
adapter_rank: 2
