"""The Hydra configs, shipped in the package as ``ftadp_torch.conf`` (``pkg://ftadp_torch.conf``)."""
