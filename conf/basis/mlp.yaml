# MLP features (last hidden layer); fixed random hidden weights unless trainable
_target_: ftadp_torch.bases.MLPBasis
hidden: [16]
activation: tanh     # tanh | sigmoid | softplus
trainable: false     # true: trained by Adam on the Bellman loss (controller.basis_lr)
scale: 1.0
seed: 0
inputs: [z, z_delayed]
