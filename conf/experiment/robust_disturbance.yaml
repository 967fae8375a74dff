# @package _global_
# an unmodelled sinusoidal acceleration w_ext (m/s^2 on v, rad/s^2 on omega) of growing
# amplitude; the controller's model knows none of it:
#   ftadp-train -m experiment=robust_disturbance
system:
  disturbance:
    _target_: ftadp_torch.systems.SinusoidDisturbance
    amplitude: 0.0      # m/s^2 and rad/s^2 (one value for both, or a pair)
    frequency: [1.0, 1.3]   # rad/s
    phase: 0.0
    bias: 0.0
trainer:
  batch_size: 4
  x0_spread: 0.2
hydra:
  sweeper:
    params:
      system.disturbance.amplitude: 0.0,0.5,1.0,2.0
      trainer.seed: 0,1,2
