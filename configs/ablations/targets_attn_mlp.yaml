# Table VII "Layers setting: Attention & MLPs" (tablora): RVLoRA on attn.qkv, mlp.fc1 and mlp.fc2.
# Paper: Abs Rel 0.052, Sq Rel 0.337, RMSE 4.224, RMSE log 0.072, d1 0.977, d2 0.999, d3 1.000.
adapter_targets: attn_mlp
