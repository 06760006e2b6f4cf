# Table VII "a, b Init.: Kaiming Normal" (tablora).
# Paper: Abs Rel 0.052, Sq Rel 0.349, RMSE 4.336, RMSE log 0.073, d1 0.975, d2 0.998, d3 1.000.
adapter_init: kaiming_normal
