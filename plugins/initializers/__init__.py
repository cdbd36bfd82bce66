"""Field initializers for the ``optimize`` stage.

The base class lives in the engine (``relupipe.initializer.Initializer``, beside ``Stage`` and
``Loss``); it is re-exported here so ``from plugins.initializers import Initializer`` keeps
working.
"""

from relupipe.initializer import Initializer

__all__ = ["Initializer"]
