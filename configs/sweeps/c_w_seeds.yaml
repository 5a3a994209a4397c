# Sweep the memory write constant c_w and the initial-weight seed on scenario 1.
# NN has no memory (one group); MANN for all c_w and seeds is one batched solve.
name: sweep_c_w_seeds
base: ../scenario1.yaml
set:
  controllers: {nn: {memory: "off"}, mann: {memory: dynamic}}
  output.tensorboard: false
  output.figures: false
  solver.solver: fast        # dopri5 as torchdiffeq takes it (agreement tested), far less overhead
grid:
  constants.c_w: [0.0, 0.25, 0.5, 0.75, 1.0]
  initial_weights.seed: [0, 1, 2]
summary: {x: constants.c_w, change: 2}
