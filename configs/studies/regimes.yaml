# Recurring regimes: does the k-th visit of a regime settle faster than the first?
# Reproduce: mann-torch study configs/studies/regimes.yaml
name: regimes
base: ../scenario1.yaml
study:
  kind: regimes
  seed_key: initial_weights.seed
  oracle: {point: 0, controller: mann}
  description: >
    The paper's plant and constants; f x 1 and x 20, switching every 5 s for 60 s (the run starts in
    regime 0, f x 1). MANN with n_s = 1, 2, 4 (slots drawn uniform for n_s > 1, so they differ), NN,
    the static memory and the gain-scaled NN (C_w = C_v = 10 (1 + c_w)); five weight seeds.
set:
  controllers:
    nn: {memory: "off"}
    nn_scaled: {memory: "off", C_w: 17.5, C_v: 17.5}
    mann_static: {memory: static}
    mann: {memory: dynamic}
    mann_ns2: {memory: dynamic, n_s: 2, initial_weights: {mu_scheme: uniform}}
    mann_ns4: {memory: dynamic, n_s: 4, initial_weights: {mu_scheme: uniform}}
  changes: {regimes: [1, 20], period: 5}
  horizon: 60
  paper: null
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
grid:
  initial_weights.seed: [0, 1, 2, 3, 4]
