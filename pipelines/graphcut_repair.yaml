name: graphcut_repair
description: >
  Face labeling without a field, made valid: isotropic remeshing (2% of the bbox diagonal,
  feature edges kept) gives the labels room, graph cut with Evocube's costs labels the faces,
  the repair stage removes opposite-label boundaries, small / under-connected charts and bad
  corners, or re-cuts with growing costs on the invalid places (recut), whichever fits better;
  then charts, polycube, renders and exports. The fast, valid baseline (16/16 valid on the
  shared meshes, at most 4.1 s each) that polycube.yaml refines.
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
  - type: boundaries
  - type: charts
  - type: polycube
  - type: render
  - type: export
