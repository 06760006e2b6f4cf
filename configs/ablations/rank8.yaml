# Table IX rank 8 (tabrankablation). adapter_alpha = rank as the authors build RVLoRA / DV-LoRA
# (lora_alpha = r), so the scale s = alpha / r stays 1 at every rank. The authors' one --lora_rank sets the
# SAM encoder's adapters too, so both change.
# Paper: Abs Rel 0.052, Sq Rel 0.327, RMSE 4.168, RMSE log 0.071, d1 0.978, d2 0.999, d3 1.000.
adapter_rank: 8
adapter_alpha: 8.0
decomp_adapter_rank: 8
decomp_adapter_alpha: 8.0
