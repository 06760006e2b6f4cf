# Table VII "LoRA methods: DV-LoRA" (tablora): EndoDAC's adapter; A, B train for 20,000 steps (about 10.4
# epochs at batch 8 on SCARED), then freeze while the vectors train.
# Paper: Abs Rel 0.052, Sq Rel 0.346, RMSE 4.301, RMSE log 0.072, d1 0.980, d2 0.998, d3 1.000.
depth_adapter: dvlora
dvlora_warmup_steps: 20000
