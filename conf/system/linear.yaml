# x' = A x + A_delay x(t - delay) + B u (user units)
_target_: ftadp_torch.systems.LinearSystem
A: [[0.0, 1.0], [-1.0, -2.0]]   # 1/s
B: [[0.0], [1.0]]               # state units per input unit per s
delay: 0.0                      # s
A_delay: null                   # 1/s
