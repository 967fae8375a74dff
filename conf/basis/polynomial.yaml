# monomials of the selected Gamma blocks, total degree in [min_degree, degree]
_target_: ftadp_torch.bases.PolynomialBasis
degree: 2
min_degree: 2
inputs: [z, z_delayed]   # Gamma blocks read: z, xd, z_delayed, xd_delayed
