# @package _global_
# Learning on against learning off, from the same initial weights and seed, for the
# default basis ([z, z_delayed]) and the paper's Gamma, on the default run's weights:
#   ftadp-train -m experiment=learning_ablation
#   ftadp-table runs/multirun/<date>/<time> --metrics cost optimality_gap class_gap value_error actor_critic_gap rms_error_tail
defaults:
  - tracking
trainer:
  optimum: {enabled: true}
  class_optimum: {enabled: true}  # the lowest cost of the actor's class (ftadp-class-optimum)
hydra:
  sweeper:
    params:
      learning: true,false
      critic_basis.inputs: "[z,z_delayed],[z,xd,z_delayed,xd_delayed]"
