# Table VII "Layers setting: Attention only" (tablora): RVLoRA on attn.qkv of every depth-ViT block.
# Paper: Abs Rel 0.052, Sq Rel 0.353, RMSE 4.426, RMSE log 0.073, d1 0.975, d2 0.998, d3 1.000.
adapter_targets: attn
