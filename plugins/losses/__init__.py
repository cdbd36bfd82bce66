"""Built-in loss plugins (one per module)."""
