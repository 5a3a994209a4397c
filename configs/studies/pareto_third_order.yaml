# Is the memory worth it? Settling time against control effort on the 3rd-order plant with a
# sinusoidal reference (configs/third_order_sinusoid.yaml: f x 2 at t = 5 s), per family.
# Reproduce: mann-torch study configs/studies/pareto_third_order.yaml
name: pareto_third_order
base: ../third_order_sinusoid.yaml
study:
  kind: pareto
  change: 1                 # t = 5 s: f x 2
  seed_key: initial_weights.seed
  oracle: {point: 121, controller: mann}   # K = 20, C_w = C_v = 10, c_w = 0.75, seed 0
  description: >
    NN, MANN, the static memory and MANN with n_s = 2 (slots drawn uniform) over K, C_w = C_v, c_w
    and ten weight seeds, on a plant of order 3 (three networks, the recursion of Sec. 3 in full);
    C_w = C_v = 40 is left out here: stiff (24,580 evaluations for one 20 s loop at K = 40, c_w = 1.5).
    The NumPy/SciPy oracle implements the paper's 2nd-order plant only: the cross-check is torchdiffeq.
set:
  controllers:
    nn: {memory: "off"}
    mann: {memory: dynamic}
    mann_static: {memory: static}
    mann_ns2: {memory: dynamic, n_s: 2, initial_weights: {mu_scheme: uniform}}
  settling: {band: 1.5e-2, relative: true}   # |e_1| <= 1.5e-3: the config's 5e-3 is never left at most gains
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
max_batch: 27               # a batch that fails is re-solved point by point: keep that small
grid:
  constants.K: [10, 20, 40]
  constants.c_w: [0.25, 0.75, 1.5]
  initial_weights.seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
zip:
  constants.C_w: [5, 10, 20]
  constants.C_v: [5, 10, 20]
