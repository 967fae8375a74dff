# baseline: saturated PI speed control through the nominal input matrix (no learning)
_target_: ftadp_torch.baselines.PIController
eps: 10.0             # input bound, N m (the ADP's)
kp: 20.0              # 1/s, scalar or per state
ki: 100.0             # 1/s^2; with kp = 20: a double pole at 10 rad/s per channel
Q: 1.0                # weights of the logged utility z^T Q z + u^T R u
R: 1.0
nominal: {}           # overrides of the system config for G_hat
