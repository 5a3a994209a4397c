# Paper Sec. 5, scenario 3: only f_1, x200 at t = 5, x2 at t = 10, x1/400 at t = 20 (cumulative: 200, 400, 1).
name: scenario3
description: "Paper scenario 3 (large changes of f_1 only); the paper shows figures but no table."
plant: {name: paper, params: {n: 2, a: 0.1, b: 0.1}}
reference: {kind: constant, value: 0.1}
changes: {scenario: 3}
constants: {K: 20, C_w: 10, C_v: 10, kappa: 0, k_z: 0, c_w: 0.75, N: 6, n_s: 1}
initial_state: [0.0, 0.0]
initial_weights: {scheme: uniform, seed: 0, scale: 1.0}
controllers:
  nn: {memory: "off", label: "NN"}
  mann: {memory: dynamic, label: "MANN"}
  mann_cw0: {memory: dynamic, c_w: 0, label: "MANN-w (c_w = 0)"}
  mann_static: {memory: static, label: "static memory M_r = c_w q"}
  nn_scaled: {memory: "off", C_w: 17.5, C_v: 17.5, label: "NN, C_w and C_v x (1 + c_w)"}
  mann_ns3: {memory: dynamic, n_s: 3, initial_weights: {scheme: uniform, seed: 0, mu_scheme: uniform, scale: 1.0}, label: "MANN, n_s = 3"}
solver: {method: dopri5, rtol: 1e-8, atol: 1e-10, dt_out: 0.01}
horizon: 30
settling: {band: 1e-3, relative: true}
