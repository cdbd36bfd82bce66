name: sphere
description: >
  The thesis's sphere (ch. 4.6): an icosphere of at least 5,000 vertices (10,242), one pin
  per label at the extremes of the principal axes, and the six-channel field optimized with
  the thesis's objective (contour alignment + area balance + smoothness). The pinned Laplace
  initializer starts from the partition that the thesis reached by slow diffusion; the run
  stops as soon as the six argmax regions are connected with exact area fractions within
  0.005 of 1/6 (metrics: optimize.iterations, optimize.evaluation). For the thesis's start use
  --set optimize.initializer=thesis. Swap the contour term by changing its 'type' (see
  sphere_plane_offsets.yaml, sphere_adjacency_direction.yaml, sphere_contour_compact.yaml).
  Then the field's argmax boundaries cut the mesh (straight inside triangles), straighten
  moves each boundary onto its plane (one linear function per chart near the boundaries, where
  that keeps the charts: planar to ~5e-5 of the diagonal, the optimized field's own boundaries
  ~1.4e-3, in metrics.straighten), the charts are measured, rendered (render_labels.png) and
  the cut mesh written with its labels (surface.ply). The sphere_*.yaml variants leave the
  field's boundaries as the contour loss made them.
stages:
  - type: icosphere
    vertices: 5000
    round: up
  - type: pins
    method: pca
  - type: optimize
    initializer: laplace
    iterations: 1000
    lr: 0.02
    schedule: onecycle
    beta_start: 5.0
    beta_end: 40.0
    stop_area_tol: 0.005
    check_every: 10
    losses:
      - {type: contour, weight: 1.0, ramp: 0.2}
      - {type: area_balance, weight: 1.0, ramp: 0.2}
      - {type: smoothness, weight: 0.01}
  # the field's exact argmax boundaries, the charts, pictures and the labelled mesh
  - type: boundaries
  - type: straighten
  - type: charts
  - type: render
  - type: export
