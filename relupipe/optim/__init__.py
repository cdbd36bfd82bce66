"""Field optimization: mesh tensors, the contour machinery shared by the contour losses,
schedules and the optimization loop."""
