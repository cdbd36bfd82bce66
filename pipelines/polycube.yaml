name: polycube
description: >
  The default chain, load to export, for real shapes (CAD and organic). best_of runs the
  labeling chain on four candidates and keeps the first by validity, then whether its target
  polycube exists (relupipe.polycube.target's LP), then fidelity (within 0.001), then boundary
  planarity: the surface midpoint-subdivided until no edge is longer
  than 2% of the bbox diagonal (every input edge kept: a CAD tessellation's lines, on which
  planar boundaries lie), with the field optimized or not used (the valid labeling, cut along
  its edges, competes), or remeshed isotropically at 2% or 1% (well-shaped triangles, feature
  edges kept; labels only). The chain: a graph cut with Evocube's costs, made valid by the
  better of the repair operators and a re-cut with growing costs on the invalid places
  (repair recut), initializes the 6-channel field exactly on its edges (labels initializer
  with ties; pins inside the charts: label_pins); a short optimization with the surface-aware
  losses (normal fidelity, feature-aware smoothness, per-component boundary planarity) moves
  the boundaries inside triangles; the exact argmax boundaries cut the mesh; an invalid cut is
  patched locally (field_repair), and a last repair falls back to face labels if it must.
  Then straighten moves each boundary of the kept labeling onto a plane (its least-squares
  plane, or the one through its two corners; the field near it set to the plane's distance,
  cut inside triangles) where that costs at most 0.15 fidelity per unit of boundary RMS
  gained and the labeling stays valid.
  Every option is scale-free (bbox diagonal, edge-weight sums), none is tuned per mesh.
vars:
  input: ../samples/lblock.obj
stages:
  - type: load
    path: ${input}
  - type: clean
  - type: best_of
    name: surface
    candidates:
      - [&subdivide {type: subdivide, method: midpoint, edge_percent: 2.0, iterations: 12, max_faces: 40000}]
      # without the field: the valid labeling, cut along its edges
      - {stages: [*subdivide], set: &labels_only {label_pins.enabled: false, optimize.enabled: false,
                                                  field_repair.enabled: false}}
      - {stages: [{type: remesh, edge_percent: 2.0}], set: *labels_only}
      # a finer remesh gives small charts room
      - {stages: [{type: remesh, edge_percent: 1.0}], set: *labels_only}
    then:
      - type: graphcut
      - type: repair
        recut: true  # also re-cut with growing costs on the invalid places; keep the better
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
        snap_value: 0.01  # a boundary within ~1% of a vertex passes through it: no sliver sub-faces
        snap: 0.001  # nor one within 0.1% of an edge from its end (tet_B0: 15 collapsed triangles -> 0)
      - type: field_repair  # an invalid cut: the field is patched where it disagrees with the repaired labels
      - type: repair
        name: repair_final
      - type: charts
    rank:  # a valid labeling first, then one whose target polycube exists (else the next candidate)
      - {metric: charts.valid}
      - {metric: charts.polycube_target}
      - {metric: charts.fidelity, tolerance: 0.001}
      - {metric: charts.planarity_rms_mean, order: min}
  - type: straighten  # each boundary onto a plane where that costs at most 0.15 fidelity per unit RMS
  - type: charts
  - type: polycube
  - type: render
  - type: export
