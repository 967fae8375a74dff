# baseline: nonlinear MPC on the nominal model with the estimated delay (CasADi + IPOPT,
# pip install 'ftadp_torch[opt]'), warm-started; see ftadp_torch/nmpc.py
_target_: ftadp_torch.nmpc.NMPCController
eps: 10.0             # input bound, N m (the ADP's)
Q: 1.0                # the cost (8): 1/(m/s)^2, 1/(rad/s)^2 (the ADP's Q1)
R: 1.0                # 1/(N m)^2, diagonal, in U(u) (9)
horizon: 1.0          # s, prediction horizon
interval: 0.05        # s, input interval and solve period
delay_estimate: null  # s; null = the nominal model's delay
max_iter: 100         # IPOPT iterations per solve
nominal: {}           # overrides of the system config for the prediction model
