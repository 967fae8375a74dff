# ftadp-train: the paper's delayed-WMR run, weighted so that optimal means tracking
# (experiment=tracking); experiment=paper_literal has the paper's printed values.
defaults:
  - system: wmr
  - reference: sinusoid
  - basis@critic_basis: polynomial
  - controller: ftadp
  - trainer: default
  - logger: tensorboard
  - hydra: default
  - _self_
  - experiment: tracking

# the actor's basis: null = the critic's (the paper's (62) uses the critic basis);
# or a basis config, e.g. `+basis@actor_basis=rbf`
actor_basis: null
# learning on (true) or off (false): both laws; controller.learn_critic / learn_actor
# set them one by one
learning: true
# the cost (8)-(9) a baseline controller is measured by (realised cost, J*): {Q, R, chi};
# null: none. A learning controller is measured by its own (controller.Q, R, chi).
cost: null
# known optimum for the SPEC section 9 checks (set by their experiments)
check: null
