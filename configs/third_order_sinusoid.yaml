# Beyond the paper: a 3rd-order strict-feedback plant (experiments/example_plants.py) tracking a sinusoid,
# with an abrupt doubling of f at t = 5.
name: third_order_sinusoid
description: "3rd-order plant, y_d = 0.1 sin(t), f x2 at t = 5 s; NN vs MANN vs c_w = 0."
plant: {factory: "experiments.example_plants:third_order", params: {g_margin: 0.1}}
reference: {kind: sinusoid, amplitude: 0.1, omega: 1.0}
changes:
  - {t: 5, kind: scale, value: 2.0}
initial_state: [0.0, 0.0, 0.0]
initial_weights: {scheme: normal, seed: 0, scale: 0.1}
solver: {method: dopri5, rtol: 1e-6, atol: 1e-8}
horizon: 20
settling: {band: 5e-2, relative: true}
