"""vggt-distill: geometry, baking, losses, training, evaluation, export and the CLI joining `model` and `renderers`."""
__version__ = "0.1.0"

import renderers  # noqa: E402,F401 - sets the thread policy (renderers/threads.py) before torch starts
