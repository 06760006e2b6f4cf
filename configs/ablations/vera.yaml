# Table VII "LoRA methods: VeRA" (tablora): frozen random A, B shared per shape, trainable vectors, in the depth
# ViT and the SAM encoder (the authors' one --lora_type sets both).
# Paper: Abs Rel 0.056, Sq Rel 0.414, RMSE 4.726, RMSE log 0.078, d1 0.972, d2 0.997, d3 0.999.
depth_adapter: vera
decomp_adapter: vera
