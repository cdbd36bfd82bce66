name: polycube
description: >
  The default chain, load to export, for real shapes (CAD and organic). The surface is refined
  two ways, each followed by the same labeling chain, and the better result is kept (best_of:
  valid, then fidelity, then planarity): an isotropic remesh (2% of the bbox diagonal, feature
  edges kept), and a midpoint subdivision of the edges longer than that, which keeps the input's
  edges (a CAD tessellation's lines, on which planar boundaries lie). On each, a graph cut with
  Evocube's costs, repaired to validity (repair stage), initializes the 6-channel field
  (labels initializer, pins inside the labeled charts: label_pins); a short optimization with the surface-aware losses (normal fidelity,
  feature-aware smoothness, per-component boundary planarity) moves the boundaries inside
  triangles; the exact argmax boundaries cut the mesh; a last repair fixes the labeling if
  the optimization broke validity (the charts are then those of the face labels). Every
  option is scale-free (bbox diagonal, edge-weight sums), none is tuned per mesh.
vars:
  input: samples/lblock.obj
stages:
  - type: load
    path: ${input}
  - type: clean
  - type: best_of
    name: surface
    candidates:
      # isotropic remesh: well-shaped triangles, best on organic shapes
      - [{type: remesh, edge_percent: 2.0}]
      # midpoint subdivision of long edges: keeps every input edge (CAD tessellation lines)
      - [{type: subdivide, method: midpoint, edge_percent: 2.0, iterations: 12, max_faces: 40000}]
    then:
      - type: graphcut
      - type: repair
      - type: label_pins
      - type: optimize
        iterations: 100
        initializer: labels
        init_options: {smooth: 0, ties: true}  # start exactly on the repaired labeling's edges
        lr: 0.002  # Adam moves every value by about lr per step, gradient or not
        schedule: constant
        beta_start: 20.0
        beta_end: 20.0
        evaluate: false
        losses:
          - {type: normal_fidelity, weight: 1.0}
          - {type: feature_smoothness, weight: 0.5}
          - {type: component_planarity, weight: 2000.0, options: {refresh: 10}}
      - type: boundaries
      - type: field_repair  # an invalid cut: the field is patched where it disagrees with the repaired labels
      - type: repair
        name: repair_final
      - type: charts
  - type: polycube
  - type: render
  - type: export
