name: partition2d
description: >
  Thesis chapter 3: one scalar per vertex of a random Delaunay mesh of a planar domain,
  pinned A = 1 (leftmost), B = -1 (rightmost), C = 0 (nearest their midpoint), optimized with
  Adam (constant lr, fixed beta) on sigmoid area balance + gradient alignment + smoothness,
  pins re-imposed after every step. Then exact evaluation (area by clipping, zero-set
  components, alignment before/after) and the pictures of thesis figs. 3.2 and 3.3.
  --var domain=notch (or lshape) for a non-convex domain, --var n=... for the vertex count.
vars:
  domain: square
  n: 1200
  iterations: 1000
stages:
  - type: domain2d
    shape: ${domain}
    n_points: ${n}
  - type: pins2d
  - type: optimize
    initializer: thesis            # the pins, N(0, 0.01^2) noise elsewhere
    optimizer: adam
    schedule: constant
    lr: 0.01
    weight_decay: 0.0
    beta_start: 20.0
    beta_end: 20.0                 # fixed sigmoid slope
    grad_clip: 0.0
    iterations: ${iterations}
    dtype: float64
    evaluate: false                # evaluate2d measures the 2D partition
    losses:
      - {type: sigmoid_area_balance, weight: 10.0, options: {samples: 4}}
      # off for the first quarter: aligning the noise of a flat start freezes many small
      # straight curves; the soft crossing test lets the optimizer dissolve stray crossings
      - {type: gradient_alignment, weight: 0.02, options: {crossing: soft, start: 0.25}}
      - {type: smoothness, weight: 0.01}
  - type: evaluate2d
    initializer: thesis            # recomputes optimize's initial field for 'before'
  - type: plot2d
