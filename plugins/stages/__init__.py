"""Built-in pipeline stages (one per module)."""
