# Beyond the paper: the paper's plant tracking a sinusoid, scenario-1 changes.
name: sinusoid_paper_plant
description: "Paper plant, y_d = 0.1 + 0.05 sin(2 t), scenario-1 changes."
plant: {name: paper}
reference: {kind: sinusoid, amplitude: 0.05, omega: 2.0, offset: 0.1}
changes: {scenario: 1}
solver: {method: dopri5, rtol: 1e-7, atol: 1e-9}
horizon: 30
settling: {band: 1e-2, relative: true}
