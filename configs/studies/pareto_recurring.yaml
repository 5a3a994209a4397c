# Is the memory worth it? Settling time against control effort on a recurring schedule (f x 1 and x 20, switching every 5 s), per family.
# Reproduce: mann-torch study configs/studies/pareto_recurring.yaml
name: pareto_recurring
base: ../scenario1.yaml
study:
  kind: pareto
  change: 7                 # t = 35 s: the 4th entry into f x 20
  seed_key: initial_weights.seed
  oracle: {point: 161, controller: mann}   # K = 20, C_w = C_v = 10, c_w = 0.75, seed 0: the paper's constants
  description: >
    NN, MANN, the static memory (M_r = c_w q) and MANN with n_s = 2 (slots drawn uniform, so they
    differ) over K, C_w = C_v, c_w and ten weight seeds; the memory-less NN does not depend on c_w
    (its points of one K, C_w and seed are one solve).
set:
  controllers:
    nn: {memory: "off"}
    mann: {memory: dynamic}
    mann_static: {memory: static}
    mann_ns2: {memory: dynamic, n_s: 2, initial_weights: {mu_scheme: uniform}}
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
  changes: {regimes: [1, 20], period: 5}
  horizon: 40
  paper: null
grid:
  constants.K: [10, 20, 40]
  constants.c_w: [0.25, 0.75, 1.5]
  initial_weights.seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
zip:
  constants.C_w: [5, 10, 20, 40]
  constants.C_v: [5, 10, 20, 40]
