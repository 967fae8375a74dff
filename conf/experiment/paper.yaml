# @package _global_
# The paper's delayed-WMR run as earlier versions defaulted to it (the figures of the
# README's tables of baselines and robustness): Q1 = I and a basis on [z, z_delayed].
