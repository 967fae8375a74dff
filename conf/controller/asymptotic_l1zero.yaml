# baseline: the ADP with b = 1 and no finite-time term (l1 = 0), the classic asymptotic
# design, started from a stabilising initial policy: the weights of the LQR of its own
# cost on the nominal model linearised without the delay (u = 0 is not stabilising: the
# robot rolls down the slope)
defaults:
  - ftadp
  - _self_
b: 1.0
l1: 0.0
critic_init: {init: lqr, low: 0.0, high: 1.0}
actor_init: {init: lqr, low: 0.0, high: 1.0}
