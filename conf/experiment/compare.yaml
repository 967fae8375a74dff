# @package _global_
# the ADP against the designs it claims to improve on, over seeds (each seed draws its
# own initial state and initial weights):
#   ftadp-compare                       # runs this sweep, writes comparison.md/.csv/.png
#   ftadp-train -m experiment=compare   # the sweep alone
trainer:
  x0_spread: 0.2
hydra:
  sweeper:
    params:
      controller: ftadp,asymptotic,asymptotic_l1zero,undelayed,pi,lqr
      trainer.seed: 0,1,2
