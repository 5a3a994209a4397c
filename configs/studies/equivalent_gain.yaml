# Is the memory a gain? For every memory point, the NN gain C_w = C_v that settles as fast, against
# three predictions (1 + c_w, 1 + c_w rho and the W-path factor gamma_1 measured in the run).
# Reproduce: mann-torch study configs/studies/equivalent_gain.yaml
# The derivation and the reading: docs/studies/equivalent_gain.md
name: equivalent_gain
base: ../scenario1.yaml
study:
  kind: equivalent_gain
  change: 2                 # t = 10 s: f x 2 after the x 20 of t = 5 s (the start-up has settled by then)
  seed_key: initial_weights.seed
  baseline: [nn_4, nn_5p66, nn_8, nn_11p3, nn_16, nn_22p6, nn_32, nn_45p3, nn_64, nn_90p5]
  margin: 0.05
  oracle: {point: 321, controller: mann}   # K = 20, C_w = C_v = 10, c_w = 0.75, N = 6, U[0, 1), seed 0: the paper's point
  description: >
    The paper's plant and scenario 1 to t = 20 s. MANN (n_s = 1), the static memory M_r = c_w q and
    MANN with n_s = 2 at K in {20, 40}, C_w = C_v in {5, 10, 20, 40}, c_w in {0.25, 0.75, 1.5},
    N in {6, 12}, four initialisations (uniform on [0, s) and s N(0, 1), s in {1, 0.1}) and ten weight
    seeds; the NN at ten gains C_w = C_v from 4 to 90.5 (factors of sqrt 2) with the same K, N,
    initialisation and seed.
set:
  controllers:
    nn_4: {memory: "off", C_w: 4, C_v: 4}
    nn_5p66: {memory: "off", C_w: 5.66, C_v: 5.66}
    nn_8: {memory: "off", C_w: 8, C_v: 8}
    nn_11p3: {memory: "off", C_w: 11.3, C_v: 11.3}
    nn_16: {memory: "off", C_w: 16, C_v: 16}
    nn_22p6: {memory: "off", C_w: 22.6, C_v: 22.6}
    nn_32: {memory: "off", C_w: 32, C_v: 32}
    nn_45p3: {memory: "off", C_w: 45.3, C_v: 45.3}
    nn_64: {memory: "off", C_w: 64, C_v: 64}
    nn_90p5: {memory: "off", C_w: 90.5, C_v: 90.5}
    mann: {memory: dynamic}
    mann_static: {memory: static}
    mann_ns2: {memory: dynamic, n_s: 2, initial_weights: {mu_scheme: uniform}}
  horizon: 20
  paper: null
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
  solver.step_control: shared   # as the committed outputs were solved (a step per plant moves them ~1e-6)
  solver.max_nfe: 300000   # the NN at C_w = 90.5 needs 40,000 evaluations alone; a batch more
record: default
max_batch: 512
grid:
  constants.K: [20, 40]
  constants.c_w: [0.25, 0.75, 1.5]
  constants.N: [6, 12]
  initial_weights.scheme: [uniform, normal]
  initial_weights.scale: [1.0, 0.1]
  initial_weights.seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
zip:
  constants.C_w: [5, 10, 20, 40]
  constants.C_v: [5, 10, 20, 40]
