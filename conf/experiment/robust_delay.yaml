# @package _global_
# delay mismatch: the controller's estimate t1hat against the true delay t1 = 0.5 s, over
# seeds (a Monte Carlo batch of 4 robots per job):
#   ftadp-train -m experiment=robust_delay
system:
  delay: 0.5
trainer:
  batch_size: 4
  x0_spread: 0.2
hydra:
  sweeper:
    params:
      controller.delay_estimate: 0.0,0.25,0.5,0.75,1.0
      trainer.seed: 0,1,2
