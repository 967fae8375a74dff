# @package _global_
# the ADP against the designs it claims to improve on, over seeds (each seed draws its
# own initial state and initial weights):
#   ftadp-compare                       # runs this sweep, writes comparison.md/.csv/.png
#   ftadp-train -m experiment=compare   # the sweep alone
# every controller measured by the ADP's cost (the paper's Q1 = I, R = 1, chi = 0.1), and
# J* of each seed's initial state (cached: computed once per seed, see ftadp_torch.optimum)
cost: {Q: 1.0, R: 1.0, chi: 0.1}
trainer:
  x0_spread: 0.2
  optimum: {enabled: true, starts: [5.0, 50.0]}
hydra:
  sweeper:
    params:
      controller: ftadp,asymptotic,asymptotic_l1zero,undelayed,pi,lqr,nmpc
      trainer.seed: 0,1,2
