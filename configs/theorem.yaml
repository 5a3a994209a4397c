# The theorem's settings (Theorem 2): kappa = 1/sqrt(K), k_z = K, on scenario 1.
# With kappa > 0 a steady error remains (docs/paper.md): of order 1e-3 while f is scaled x20, x40 (5 <= t < 20), ~9e-5 after; so neither band settles early changes.
name: theorem
description: "Scenario 1 with the theorem's constants kappa = 1/sqrt(K) = 0.2236, k_z = K = 20."
plant: {name: paper, params: {n: 2}}
reference: {kind: constant, value: 0.1}
changes: {scenario: 1}
constants: {K: 20, C_w: 10, C_v: 10, kappa: 0.22360679774997896, k_z: 20, c_w: 0.75, N: 6, n_s: 1}
initial_weights: {scheme: uniform, seed: 0}
solver: {method: dopri5, rtol: 1e-8, atol: 1e-10}
horizon: 30
settling: {band: 1e-2, relative: true}
