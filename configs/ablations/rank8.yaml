# Table IX rank 8 (tabrankablation). adapter_alpha stays 4 (s = 0.5).
# Paper: Abs Rel 0.052, Sq Rel 0.327, RMSE 4.168, RMSE log 0.071, d1 0.978, d2 0.999, d3 1.000.
adapter_rank: 8
