# Table VII "LoRA methods: DV-LoRA" (tablora): EndoDAC's adapter in the depth ViT and the SAM encoder (the
# authors' one --lora_type sets both), run as the authors' trainer runs it: its warm-up switch is computed and
# never used, so u, v never train and A, B train throughout (the row trains like RVLoRA). EndoDAC's paper
# switch (A, B for 20,000 steps, then u, v; about epoch 10.4 at batch 8 on SCARED) is
# --dvlora_train_vectors true.
# Paper: Abs Rel 0.052, Sq Rel 0.346, RMSE 4.301, RMSE log 0.072, d1 0.980, d2 0.998, d3 1.000.
depth_adapter: dvlora
decomp_adapter: dvlora
dvlora_warmup_steps: 20000
dvlora_train_vectors: false
