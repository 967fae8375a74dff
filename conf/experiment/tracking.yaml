# @package _global_
# The default run: the paper's delayed WMR and reference, weighted so that tracking is the
# optimal behaviour. Under the paper's Q1 = I, R = 1 the optimum barely tracks (holding the
# speed up the slope costs more than the error: J* = 30.87, tail RMS of |z| 0.77); with
# Q1 = 1e4 the optimum's own tail RMS is 8.5e-4 (J* = 871.4, `ftadp-optimum`, see README).
# The paper's Gamma (psi = [z, x_d] now and delayed) and initial weights that inject no
# random feed-forward: the LQR of the ADP's own cost (zeros on every cross term).
critic_basis:
  inputs: [z, xd, z_delayed, xd_delayed]
controller:
  Q: 10000.0
  critic_init: {init: lqr}
  actor_init: {init: lqr}
# a baseline swapped in (controller=lqr, nmpc, pi) is designed with these weights and
# measured by the same cost; the learning controller's initial weights above it leaves
cost:
  Q: ${controller.Q}
  R: ${controller.R}
  chi: ${oc.select:controller.chi,0.1}
  Q_delay: ${oc.select:controller.Q_delay,0.0}
