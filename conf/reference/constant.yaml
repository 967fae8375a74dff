# x_d = value (units of the controlled states); zeros = regulation
_target_: ftadp_torch.systems.ConstantReference
value: [0.0, 0.0]
