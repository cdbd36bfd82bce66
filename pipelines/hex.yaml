name: hex
description: >
  The default polycube chain (polycube.yaml's stages up to its polycube, unchanged) followed by the volume stages:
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
    workers: auto  # the candidates at once, one per core (the same result as one after another)
    candidates:
      - [{type: subdivide, method: midpoint, edge_percent: 2.0, iterations: 12, max_faces: 20000, fit_budget: true}]
      - [{type: remesh, edge_percent: 2.0}]
      # a finer remesh gives small charts room
      - [{type: remesh, edge_percent: 1.0}]
    then:
      - type: graphcut
      - type: repair
        recut: true  # also re-cut with growing costs on the invalid places; keep the better
        realize: true  # and split a chart that would lie at two heights by a step (or fold the step onto its plane), so the target polycube exists
      - type: boundaries
        snap_value: 0.01  # a boundary within ~1% of a vertex passes through it: no sliver sub-faces
        snap: 0.001  # nor one within 0.1% of an edge from its end (tet_B0: 15 collapsed triangles -> 0)
      - type: repair
        name: repair_final
      - type: charts
    # a graph cut valid as it came, whose target polycube exists: the finer surfaces are there to
    # give small charts room, which it does not need (CAD shapes: the later ones are not run)
    stop_when: [repair.before.valid, charts.valid, charts.polycube_target]
    rank:  # a valid labeling first, then one whose target polycube exists (else the next candidate)
      - {metric: charts.valid}
      - {metric: charts.polycube_target}
      - {metric: charts.fidelity, tolerance: 0.001}
      - {metric: charts.planarity_rms_mean, order: min}
  - type: best_of
    name: map
    candidates:
      - [{type: straighten, workers: auto}]  # each boundary onto a plane where that costs at most 0.15 fidelity per unit RMS
      - []  # the labeling as it is, when the straightened one's polycube is no embedding
    then:
      - type: charts
      - type: polycube
    stop_when: [polycube.embedding]
    rank:
      - {metric: polycube.embedding}
      - {metric: charts.planarity_rms_mean, order: min}
  - type: tetrahedralize
  - type: volume_map
  - type: hexmesh
  - type: render
  - type: export
