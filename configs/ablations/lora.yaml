# Table VII "LoRA methods: LoRA" (tablora) and Table VIII LoRA rows (zero-shot SERV-CT / EndoNeRF).
# Plain LoRA in the depth ViT's MLPs and in the SAM encoder's last 3 blocks (the authors' one --lora_type sets
# both); alpha 1 with r 4 (s = 0.25) as the authors' LoRA baseline.
# Paper (SCARED): Abs Rel 0.050, Sq Rel 0.321, RMSE 4.182, RMSE log 0.070, d1 0.980, d2 0.998, d3 1.000.
depth_adapter: lora
adapter_alpha: 1.0
decomp_adapter: lora
decomp_adapter_alpha: 1.0
