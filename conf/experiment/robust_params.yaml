# @package _global_
# plant parameter mismatch: the true mass and drawbar resistance vary, the controller's
# nominal model G_hat keeps the design values (20 kg, 2 N):
#   ftadp-train -m experiment=robust_params
controller:
  nominal:
    mass: 20.0
    drawbar_resistance: 2.0
trainer:
  batch_size: 4
  x0_spread: 0.2
hydra:
  sweeper:
    params:
      system.mass: 14.0,20.0,26.0
      system.drawbar_resistance: 0.0,2.0,6.0
      trainer.seed: 0,1,2
