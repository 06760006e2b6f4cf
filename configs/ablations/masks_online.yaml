# Table XIII "w/ lambda_mes, degraded masks" (tabmaskrobust), as the authors run it: the SAM label maps of each
# training batch are perturbed online (endoufm.masks.perturb_label_maps): with p 0.8 a dilation or erosion
# (max-pool / min-pool of the label ids, odd kernel 3..15), then with p 0.5 one to three 10..29 px blocks of a
# new id; one draw per batch, seeded from --seed and the step.
# Paper: Abs Rel 0.051, Sq Rel 0.326, RMSE 4.195, RMSE log 0.070, d1 0.982, d2 0.999, d3 1.000.
mask_perturbation: online
