# monomials of the selected Gamma blocks, total degree in [min_degree, degree]
_target_: ftadp_torch.bases.PolynomialBasis
degree: 2
min_degree: 2
z_factor: false          # true: only the monomials with a factor of z (the others move no input; in a critic they blur the value's level)
nuisance: false          # critic only, with trainer.improve_by=off_policy: the monomials without a factor of z stay in the solve as nuisance regressors and leave the value
level: false             # true: the constant 1 as a first feature (the value's level; moves no input)
inputs: [z, z_delayed]   # Gamma blocks read: z, xd, z_delayed, xd_delayed
