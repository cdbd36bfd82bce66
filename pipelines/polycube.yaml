name: polycube
description: >
  The default chain, load to export, for real shapes (CAD and organic). best_of runs the
  labeling chain on three versions of the surface and keeps the first by validity, then whether
  its target polycube exists (relupipe.polycube.target's LP), then fidelity (within 0.001), then
  boundary planarity (a candidate whose graph cut is valid as it came and whose target polycube
  exists leaves the later ones unrun: they are there to give small charts room): the surface midpoint-subdivided until no edge is longer than 2% of the
  bbox diagonal, or than the least length whose subdivision stays within 20000 faces (every
  input edge kept: a CAD tessellation's lines, on which planar boundaries lie; the polycube's
  cost grows with the faces: the shared CAD meshes keep their validity, charts and fidelity, the tray at 18k faces instead of 32k), or remeshed isotropically at 2% or 1% (well-shaped triangles, feature edges kept). The
  chain: a graph cut with Evocube's costs, made valid by the better of the repair operators and
  a re-cut with growing costs on the invalid places (repair recut), cut along its edges. Then
  straighten moves each boundary of the kept labeling onto a plane, or part of the way there:
  the field near it is set to the plane's distance and cut inside triangles, where that costs at
  most 0.15 fidelity per unit of boundary RMS gained and the labeling stays valid. Then the polycube: of the
  straightened labeling, or, only when that one is no embedding, of the labeling as it was
  (best_of map, stop_when). (An optimized field candidate, 100
  steps of the surface losses from the labeling's tie field, never gave a better final result
  on the shared meshes once straightened, and cost 10-26 s of each run: see sphere.yaml for
  the optimizer.) Every option is scale-free (bbox diagonal, edge-weight sums), none is tuned
  per mesh.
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
      - [{type: straighten, workers: auto}]  # each boundary onto a plane where that costs at most 0.15 fidelity per unit RMS (its moves scored on every core)
      - []  # the labeling as it is, when the straightened one's polycube is no embedding
    then:
      - type: charts
      - type: polycube
    stop_when: [polycube.embedding]
    rank:
      - {metric: polycube.embedding}
      - {metric: charts.planarity_rms_mean, order: min}
  - type: render
  - type: export
