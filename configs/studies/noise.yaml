# Sensor noise over ten minutes: does anything drift or diverge, with and without sigma-modification?
# Reproduce: mann-torch study configs/studies/noise.yaml
name: noise
base: ../scenario1.yaml
study:
  kind: noise
  seed_key: noise.seed
  oracle: {point: 0, controller: mann}   # kappa 0, flat spectrum, noise seed 0
  description: >
    The paper's plant and constants, the constant reference y_d = 0.1 and no plant change, 600 s;
    measurement noise of std 1e-2 on both states, up to 20 Hz with a flat spectrum (band-limited) or
    log-spaced over three decades below 20 Hz (broadband, 1/f); ten noise draws; kappa in {0, 0.01,
    0.1, 1} (eq. nnupdate's sigma-modification). NN and MANN (n_s = 1).
set:
  controllers:
    nn: {memory: "off"}
    mann: {memory: dynamic}
  changes: []
  noise: {std: 1.0e-2, bandwidth: 20, seed: 0}
  horizon: 600
  paper: null
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
  solver.rtol: 1.0e-8   # the slopes at kappa > 0 are ~1e-7 per s: the solve must be finer than that
  solver.atol: 1.0e-10
  solver.max_nfe: 20000000
max_batch: 80
grid:
  constants.kappa: [0.0, 0.01, 0.1, 1.0]
  noise.spectrum: [flat, log]
  noise.seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
