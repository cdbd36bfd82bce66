name: polycube_coarse
description: >
  The default chain (pipelines/polycube.yaml) with a coarse-to-fine field optimization (issue #7):
  after the graph cut, its repair and the label pins, the mesh is simplified to about a quarter
  of its faces (quadric edge collapse, boundary / normals / topology kept, planar quadric on;
  coarsen stage), the labels and pins follow to the coarse mesh, the field is optimized there
  with more iterations (each is about 4x cheaper), carried back to the full mesh by closest-point
  barycentric interpolation (refine stage) and refined there with a few iterations (field
  initializer). The cut, the final repair, charts, polycube, render and export are as in
  polycube.yaml. Every option is scale-free. Measured on the 16 shared meshes (2-core CPU): valid on
  16/16 like polycube.yaml, but fidelity lower on 10 (bunny 0.833 -> 0.789, octopus 0.796 -> 0.558:
  one 2% remesh, no best_of; small charts do not survive the coarse mesh, the final repair mends
  them), and a coarse iteration is only
  2-2.5x cheaper than a fine one at these sizes (overheads), so 200 + 30 iterations cost about 1.3x
  polycube.yaml's 100 (single-thread loop time): it pays for long optimizations on large meshes, not for this short refinement.
vars:
  input: ../samples/lblock.obj
stages:
  - type: load
    path: ${input}
  - type: clean
  - type: remesh
    edge_percent: 2.0
  - type: graphcut
  - type: repair
    recut: true  # also re-cut with growing costs on the invalid places; keep the better
  - type: label_pins
  - type: coarsen
    fraction: 0.25
  - type: optimize
    name: optimize_coarse
    iterations: 200
    initializer: labels
    init_options: {smooth: 0, ties: true}  # start exactly on the (carried) repaired labeling's edges
    lr: 0.002
    schedule: constant
    beta_start: 20.0
    beta_end: 20.0
    evaluate: false
    losses:
      - {type: normal_fidelity, weight: 1.0}
      - {type: feature_smoothness, weight: 0.5}
      - {type: component_planarity, weight: 2000.0, options: {refresh: 10}}
  - type: refine
  - type: optimize
    name: optimize_fine
    iterations: 30
    initializer: field
    lr: 0.002
    schedule: constant
    beta_start: 20.0
    beta_end: 20.0
    evaluate: false
    losses:
      - {type: normal_fidelity, weight: 1.0}
      - {type: feature_smoothness, weight: 0.5}
      - {type: component_planarity, weight: 2000.0, options: {refresh: 10}}
  - type: boundaries
  - type: field_repair
  - type: repair
    name: repair_final
  - type: charts
  - type: polycube
  - type: render
  - type: export
