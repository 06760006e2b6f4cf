# Table IX rank 2 (tabrankablation). adapter_alpha = rank as the authors build RVLoRA / DV-LoRA
# (lora_alpha = r), so the scale s = alpha / r stays 1 at every rank. The authors' one --lora_rank sets the
# SAM encoder's adapters too, so both change.
# Paper: Abs Rel 0.060, Sq Rel 0.503, RMSE 5.248, RMSE log 0.085, d1 0.968, d2 0.995, d3 0.999.
adapter_rank: 2
adapter_alpha: 2.0
decomp_adapter_rank: 2
decomp_adapter_alpha: 2.0
