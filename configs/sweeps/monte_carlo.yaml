# Monte Carlo robustness of MANN on the paper's scenario 1: 10^6 closed loops of 30 s over initial
# weights (100 seeds), initial states (10 x 10) and gains (K, c_w: 10 x 10). Sized for a cluster
# (docs/scaling.md estimates its cost); on one machine, at reduced size (16 loops):
#
#   mann-torch sweep configs/sweeps/monte_carlo.yaml --set 'grid={initial_weights.seed: [0, 1, 2, 3],
#     initial_state.0: [0.0, 0.05], initial_state.1: [0.0], constants.K: [20, 30], constants.c_w: [0.75]}'
#
# On a Ray cluster: add --backend ray --address HEAD_IP:6379; interrupted, finish it with
# mann-torch sweep --resume RUN_DIR [--backend ray --address ...].
name: monte_carlo
base: ../scenario1.yaml
max_points: 1000000          # explicit: the default cap (10,000) catches a grid made too big by mistake
max_batch: 4096              # one Ray task per 4096 loops (docs/scaling.md: the per-task overhead)
set:
  controllers: {mann: {memory: dynamic}}
  output.tensorboard: false
  output.figures: false
  solver.solver: fast        # dopri5 as torchdiffeq takes it, far less overhead
grid:
  initial_weights.seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23,
    24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50,
    51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77,
    78, 79, 80, 81, 82, 83, 84, 85, 86, 87, 88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99]
  initial_state.0: [-0.1, -0.075, -0.05, -0.025, 0.0, 0.025, 0.05, 0.075, 0.1, 0.125]
  initial_state.1: [-0.1, -0.075, -0.05, -0.025, 0.0, 0.025, 0.05, 0.075, 0.1, 0.125]
  constants.K: [10, 15, 20, 25, 30, 35, 40, 45, 50, 55]
  constants.c_w: [0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0, 1.25]
summary: {x: constants.c_w, change: 2}
