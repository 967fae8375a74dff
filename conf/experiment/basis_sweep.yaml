# @package _global_
#   ftadp-train -m experiment=basis_sweep
hydra:
  sweeper:
    params:
      basis@critic_basis: polynomial,rbf,mlp
