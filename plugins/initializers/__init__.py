"""Built-in field initializers (one per module; the contract is ``relupipe.initializer``)."""
