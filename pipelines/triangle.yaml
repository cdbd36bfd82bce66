name: triangle
description: >
  Thesis chapter 2 (fig. 2.1): one triangle with vertex values 1, -1, 0.5, interpolated
  linearly and through ReLU, Heaviside and a sharp sigmoid. Writes triangle.png.
stages:
  - type: triangle_figure
    values: [1.0, -1.0, 0.5]
    beta: 10.0
