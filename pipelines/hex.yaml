name: hex
description: >
  The default polycube chain (polycube.yaml's stages, unchanged) followed by the volume stages:
  tetrahedralize the cut surface with TetGen keeping its vertices (the polycube positions of
  the tets' boundary), the foldover-free volumetric polycube map (harmonic start, Garanzha et
  al. 2021 untangling), then hexmesh: chart planes quantized to a cell of 4% of the polycube's
  diagonal (milp), the integer grid inside the quantized polycube mapped back, boundary
  vertices projected onto the surface, smoothed without inverting a hex; writes hex.mesh
  (Medit Hexahedra, as HexaLab opens it), hex.vtk and volume_map.vtk.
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
  - type: straighten  # each boundary onto a plane where that costs at most 0.15 fidelity per unit RMS
  - type: charts
  - type: polycube
  - type: tetrahedralize
  - type: volume_map
  - type: hexmesh
  - type: render
  - type: export
