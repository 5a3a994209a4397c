# Paper Sec. 5, scenario 2 (additive): f_i + 0.001 from t = 0, + 0.05 from t = 5, + 0.1 from t = 10, + 0.001 from t = 20.
# (The paper's table caption calls it "Scenario 3": a typo, docs/paper.md.)
name: scenario2
description: "Paper scenario 2 (additive changes of f_1, f_2) with the paper's constants; NN vs MANN vs c_w = 0, plus ablations."
plant: {name: paper, params: {n: 2, a: 0.1, b: 0.1}}
reference: {kind: constant, value: 0.1}
changes: {scenario: 2}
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
paper:
  settling_times:
    nn: [2.43, null, 3.97]
    mann: [1.60, null, 2.63]
