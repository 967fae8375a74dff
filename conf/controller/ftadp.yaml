# Finite-time ADP controller, SPEC sections 3-6
_target_: ftadp_torch.controller.FTADPController
b: 0.75               # 1/2 < b <= 1; b < 1 is the finite-time term sig(z)^(2b-1)
l1: [100.0, 5.0]      # finite-time gain, scalar or one per state (speed, yaw)
eps: 10.0             # saturation bound of each input, N m
Q: 1.0                # Q1 on z: scalar, diagonal or matrix (1/(m/s)^2, 1/(rad/s)^2)
Q_delay: 0.0          # Q2 on z(t - t1hat)
R: 1.0                # diagonal input weight, 1/(N m)^2
chi: 0.1              # discount, 1/s (the paper's gamma = 0.10)
t0: 10.0              # horizon of (8), s; kappa = 1 - exp(-chi t0)
kappa: null           # null = derived from chi and t0
window: 0.05          # IRL window T, s (the paper's lambda = 0.05)
delay_estimate: null  # t1hat, s; null = the plant's true delay
alpha_c: 0.13         # critic learning rate (52)
alpha_a: 0.12         # actor learning rate (68)
eta: 0.0              # actor leakage, 1/s
mode: sliding         # sliding (law every dt) | sampled (once per window)
actor_leak_target: zero   # zero (paper) | critic
probing_correction: true  # the noise term of the IRL residual (see FTADPController)
ft_value: false       # true: the finite-time term's value l1 |z|^(2b)/(2b) is part of the critic's L_hat and its residual (63), so (62) is greedy for the value the critic learns (beyond the paper)
n_lkf: 10             # pieces of the Lyapunov-Krasovskii functional (70)
Q3: 1.0
learn_critic: ${learning}
learn_actor: ${learning}
probing:
  amplitude: 0.0      # input units, N m
  frequencies: [1.0, 3.7, 7.3, 11.1]  # rad/s
  t_off: .inf         # s
  decay: null         # s
  seed: 0
replay:               # experience replay of the critic (concurrent learning), beyond the paper
  size: 0             # slots of recorded windows, 0 = off
  every: 10           # critic steps between recordings
  keep: recent        # recent (a ring) | largest (keeps the windows of largest |Delta_phi|)
  solver: gradient    # gradient (the law (65) on the stack) | least_squares
  gain: 10.0          # 1/s, the least-squares form's rate (gain * dt < 2)
  actor_waits: false  # the actor learns only once the stack spans the critic's features
  rcond: 1.0e-6       # excited directions: Gram eigenvalues above rcond * the largest
extrapolation:        # model-based Bellman-error extrapolation of the critic (Kamalapurkar et al. 2016), beyond the paper
  points: 0           # points about the measured state, on the nominal model, 0 = off
  spread: 0.1         # scale of the points' offsets of z per state (units of the states), a scalar or one per state
  gain: 100.0         # 1/s, the critic's rate to the points' least-squares solution (gain * dt < 2)
  rcond: 1.0e-6       # excited directions: Gram eigenvalues above rcond * the largest
  seed: 0             # the offsets' draw
  times: 1            # the points' times ahead of t, evenly over [0, horizon] (the reference's course ahead)
  horizon: 0.0        # s, at most t1hat - dt: the delayed block psi(t + s - t1hat) is recorded that far ahead
  follow: false       # the offsets follow the error: scaled by max(|z|, floor), spread then per unit of |z|
  floor: 1.0e-3       # with follow: the offsets' smallest scale (units of the states), > 0
critic_init: {init: uniform, low: 0.0, high: 1.0, q_scale: 1.0}  # the paper's rand(1, l); q_scale: init lqr's Q1 factor
actor_init: {init: uniform, low: 0.0, high: 1.0, q_scale: 1.0}
nominal: {}           # overrides of the system config for the controller's model G_hat
basis_lr: 0.001       # Adam step of a trainable basis
