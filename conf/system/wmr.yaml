# Wheeled mobile robot, eqs. (102)-(104); SI units. Defaults: a small field robot.
_target_: ftadp_torch.systems.WheeledMobileRobot
mass: 20.0               # m, kg
inertia: 1.0             # I, yaw inertia about the centre of motion, kg m^2
wheel_radius: 0.1        # r_s, m
half_track_left: 0.25    # d1, m
half_track_right: 0.25   # d2, m
com_offset: 0.05         # d_w, centre of mass ahead of the axle, m
slip_angle: 0.0          # beta_w, rad
slip_angle_rate: 0.0     # beta_w', rad/s
slope: 0.05              # theta_s, ground slope, rad
slope_direction: 0.0     # o, rad
gravity: 9.81            # g0, m/s^2
drawbar_resistance: 2.0  # f_DP, N
yaw_resistance: 0.5      # tau_R, N m
rolling_coeff: [0.005, 0.005]     # RC0_i, lever arm of rolling resistance, m
slip_coeff: [0.02, 0.02]          # k_i, m per unit slip
slip: [0.02, 0.02]                # s_i, dimensionless
ripple_amplitude: [0.001, 0.001]  # A_i, m
ripple_lugs: 4.0                  # n_L, lugs per wheel turn
ripple_phase: [0.0, 0.0]          # xi_i, rad
normal_load: null                 # F_N,i, N (null = m g0 cos(theta_s) / 2)
delay: 0.5                        # t1, true state delay, s
D: [[-0.2, 0.0], [0.0, -0.2]]     # delayed coupling h(v) = D tanh(v), 1/s^2 (v row), rad/s^2 (omega row)
disturbance: null                 # w_ext(t), e.g. {_target_: ftadp_torch.systems.SinusoidDisturbance, amplitude: 0.5}
