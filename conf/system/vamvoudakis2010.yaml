# Vamvoudakis & Lewis (Automatica 2010), nonlinear benchmark; dimensionless, undelayed
_target_: ftadp_torch.systems.VamvoudakisLewis2010
