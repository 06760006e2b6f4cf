# Table VII "a, b Init.: Uniform" (tablora): RVLoRA's frozen vectors drawn uniform.
# Paper: Abs Rel 0.054, Sq Rel 0.395, RMSE 4.634, RMSE log 0.076, d1 0.979, d2 0.997, d3 1.000.
adapter_init: uniform
