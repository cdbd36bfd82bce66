"""The thesis's chapters 2 and 3 as stages and losses: one triangle's activated interpolation,
and the two-region partition of a 2D mesh (domain, pins, losses, evaluation, plots)."""
