# Recurring regimes: is a regime recovered faster when it comes back, and does any family recall it?
# Reproduce: mann-torch study configs/studies/regimes.yaml
name: regimes
base: ../scenario1.yaml
study:
  kind: regimes
  seed_key: initial_weights.seed
  margin: 0.05
  oracle: {point: 20, controller: mann}   # f x 1 and x 20, weight seed 0
  description: >
    The paper's plant and constants. The start-up settles for 20 s, then the plant switches between
    two regimes every 6 s to t = 92 s (six entries into each): f x 1 and f x m for m in {2, 5, 20,
    100} (the change's magnitude), f x 1 and x -1 (f's sign flips), an offset f + 0 and f + 0.05, and
    f_1 x 20 against f_2 x 20 (the two regimes need different weights). NN at the paper's gain and
    at C_w = C_v = 15 (the memory's equivalent gain at the paper's point, docs/studies/equivalent_gain.md),
    the static memory, MANN with n_s = 1, 2, 4 (slots drawn uniform for n_s > 1, so they differ); ten
    weight seeds.
set:
  controllers:
    nn: {memory: "off"}
    nn_15: {memory: "off", C_w: 15, C_v: 15}
    mann_static: {memory: static}
    mann: {memory: dynamic}
    mann_ns2: {memory: dynamic, n_s: 2, initial_weights: {mu_scheme: uniform}}
    mann_ns4: {memory: dynamic, n_s: 4, initial_weights: {mu_scheme: uniform}}
  horizon: 92
  paper: null
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
  solver.step_control: shared   # as the committed outputs were solved (a step per plant moves them ~1e-6)
grid:
  changes:
    - {regimes: [1, 2], period: 6, start: 20}
    - {regimes: [1, 5], period: 6, start: 20}
    - {regimes: [1, 20], period: 6, start: 20}
    - {regimes: [1, 100], period: 6, start: 20}
    - {regimes: [1, -1], period: 6, start: 20}
    - {regimes: [0, 0.05], period: 6, start: 20, kind: shift}
    - {regimes: [[20, 1], [1, 20]], period: 6, start: 20}
  initial_weights.seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
