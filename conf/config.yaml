# ftadp-train: the paper's delayed-WMR run by default (experiment=paper).
defaults:
  - system: wmr
  - reference: sinusoid
  - basis@critic_basis: polynomial
  - controller: ftadp
  - trainer: default
  - logger: tensorboard
  - hydra: default
  - _self_
  - experiment: paper

# the actor's basis: null = the critic's (the paper's (62) uses the critic basis);
# or a basis config, e.g. `+basis@actor_basis=rbf`
actor_basis: null
# known optimum for the SPEC section 9 checks (set by their experiments)
check: null
