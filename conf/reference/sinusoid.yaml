# x_d,i = offset_i + amplitude_i sin(frequency t + phase_i); the paper's:
# x_d1 = 1.2 + 0.5 sin(0.05 t) m/s, x_d2 = 0.5 cos(0.05 t) rad/s
_target_: ftadp_torch.systems.SinusoidReference
offset: [1.2, 0.0]              # m/s, rad/s
amplitude: [0.5, 0.5]           # m/s, rad/s
frequency: 0.05                 # rad/s
phase: [0.0, 1.5707963267948966]  # rad
