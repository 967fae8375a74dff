# Gaussian RBFs exp(-|G - c|^2 / (2 width^2)); centres on a grid or sampled
_target_: ftadp_torch.bases.RBFBasis
centers: grid        # grid | sample
per_dim: 3
n_centers: 32        # with centers=sample
low: -1.0            # units of Gamma
high: 1.0
width: 1.0           # units of Gamma
seed: 0
inputs: [z, z_delayed]
