# Sensor noise: steady-state error and weight drift with and without sigma-modification (kappa).
# Reproduce: mann-torch study configs/studies/noise.yaml
name: noise
base: ../scenario1.yaml
study:
  kind: noise
  seed_key: noise.seed
  oracle: {point: 12, controller: mann}   # std 1e-3, kappa 0, noise seed 0
  description: >
    The paper's plant and constants, the constant reference y_d = 0.1 and no plant change, 60 s;
    band-limited measurement noise (20 Hz) of each std on both states, three noise draws per std;
    kappa = 0 (no sigma-modification) and kappa = 1 (eq. nnupdate's -kappa ||e|| Z_hat term).
set:
  controllers:
    nn: {memory: "off"}
    mann: {memory: dynamic}
    mann_static: {memory: static}
  changes: []
  noise: {std: 0.0, bandwidth: 20, seed: 0}
  horizon: 60
  paper: null
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
  solver.rtol: 1.0e-6
  solver.atol: 1.0e-8
  solver.max_nfe: 1000000
grid:
  noise.std: [0.0, 1.0e-4, 1.0e-3, 1.0e-2]
  constants.kappa: [0.0, 1.0]
  noise.seed: [0, 1, 2]
