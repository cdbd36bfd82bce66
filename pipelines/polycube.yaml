name: polycube
description: >
  The whole chain, load to export: clean the mesh, pin one vertex per label, optimize the
  6-channel field (normal-driven initialization, normal fidelity + feature-aware smoothness +
  per-component boundary planarity), cut the mesh along the exact argmax boundaries
  f_i = f_j inside triangles (conforming cut mesh), build the chart graph and its validity,
  deform the cut mesh into a polycube, render and export. On the bundled L-block it runs in
  well under a minute on a laptop CPU.
  The default pins are the L-block's face centres (box-like shapes tie at bbox corners under
  the pca / bbox pins); for another input use e.g. --set pins.method=pca.
vars:
  input: samples/lblock.obj
stages:
  - type: load
    path: ${input}
  - type: clean
  - type: pins
    method: points
    points: [[2.0, 0.5, 0.5], [0.0, 1.0, 0.5], [1.0, 2.0, 0.5], [1.0, 0.0, 0.5], [1.0, 1.0, 1.0], [1.0, 1.0, 0.0]]
  - type: optimize
    iterations: 30
    initializer: normals
    beta_start: 10.0
    beta_end: 40.0
    progress: false
    losses:
      - {type: normal_fidelity, weight: 1.0}
      - {type: feature_smoothness, weight: 1.0}
  - type: boundaries
  - type: charts
  - type: polycube
  - type: render
    backend: matplotlib  # auto: open3d's offscreen renderer when it starts (slow to start here)
  - type: export
