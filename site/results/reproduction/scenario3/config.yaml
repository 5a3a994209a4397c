name: scenario3
description: Paper scenario 3 (large changes of f_1 only); the paper shows figures
  but no table.
plant:
  name: paper
  factory: null
  params:
    n: 2
    a: 0.1
    b: 0.1
reference:
  kind: constant
  value: 0.1
changes:
  scenario: 3
noise: null
device: cpu
controllers:
  nn:
    memory: 'off'
    label: NN
  mann:
    memory: dynamic
    label: MANN
  mann_cw0:
    memory: dynamic
    c_w: 0.0
    label: MANN-w (c_w = 0)
  mann_static:
    memory: static
    label: static memory M_r = c_w q
  nn_scaled:
    memory: 'off'
    C_w: 17.5
    C_v: 17.5
    label: NN, C_w and C_v x (1 + c_w)
  mann_ns3:
    memory: dynamic
    n_s: 3
    initial_weights:
      scheme: uniform
      seed: 0
      scale: 1.0
      mu_scheme: uniform
      file: null
    label: MANN, n_s = 3
constants:
  K: 20.0
  C_w: 10.0
  C_v: 10.0
  kappa: 0.0
  k_z: 0.0
  c_w: 0.75
  N: 6
  n_s: 1
initial_state:
- 0.0
- 0.0
initial_weights:
  scheme: uniform
  seed: 0
  scale: 1.0
  mu_scheme: zeros
  file: null
solver:
  method: dopri5
  rtol: 1.0e-08
  atol: 1.0e-10
  step_size: null
  dt_out: 0.01
  max_segment: 1.0
  max_abs_state: 100000000.0
  max_nfe: 100000
  max_wall_s: null
  solver: torchdiffeq
  compile: false
  rhs: auto
horizon: 30.0
settling:
  band: 0.001
  relative: true
output:
  dir: runs
  tensorboard: true
  figures: true
  save_trajectory: true
  tensorboard_points: 1000
  progress: true
  baseline: null
  memory_figure_change: 3
  figure_formats:
  - png
paper: null
