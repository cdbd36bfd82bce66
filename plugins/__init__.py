"""Built-in stages and losses of relupipe, registered through entry points like any plugin."""
