# @package _global_
# the true delay over seeds (a Monte Carlo batch of robots per job):
#   ftadp-train -m experiment=delay_sweep
trainer:
  batch_size: 8
  x0_spread: 0.2
hydra:
  sweeper:
    params:
      system.delay: 0.0,0.25,0.5,1.0
      trainer.seed: 0,1
