# @package _global_
# b = 1 (asymptotic) against b < 1 (finite time), everything else equal:
#   ftadp-train -m experiment=ablation_b
hydra:
  sweeper:
    params:
      controller.b: 0.75,1.0
