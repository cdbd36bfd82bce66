name: polycube
description: >
  Load a mesh, clean it and export it. Later stages (field optimization, boundaries, charts,
  polycube) extend this chain.
vars:
  input: samples/lblock.obj
stages:
  - type: load
    path: ${input}
  - type: clean
  - type: export
