name: graphcut
description: >
  Baseline: per-face polycube labeling by graph cut with Evocube's costs (alpha-expansion,
  data 3 x (1 - exp(-0.5 ((n.a - 1)/0.2)^2)), pairwise 1 x exp(-0.5 ((n_p.n_q - 1)/0.25)^2),
  two expansion sweeps) on the cleaned input mesh, then its charts, validity and polycube.
  Boundaries follow mesh edges (they zig-zag), which is what the field pipelines improve on.
vars:
  input: ../samples/lblock.obj
stages:
  - type: load
    path: ${input}
  - type: clean
  - type: graphcut
  - type: boundaries
  - type: charts
  - type: polycube
  - type: render
  - type: export
