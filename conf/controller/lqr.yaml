# baseline: LQR on the nominal robot linearised without its delay (scipy CARE), clipped
_target_: ftadp_torch.baselines.LQRController
eps: 10.0             # input bound, N m (the ADP's)
Q: 100.0              # state weight, 1/(m/s)^2 and 1/(rad/s)^2
R: 1.0                # input weight, 1/(N m)^2
operating_point: null # linearisation point of the controlled states; null = x_d(0)
feedforward: true     # u_ff from the reference rate through the linear model
nominal: {}           # overrides of the system config for the design model
