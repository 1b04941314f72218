"""vggt-distill: geometry, baking, losses, training, evaluation, export and the CLI joining `model` and `renderers`."""
__version__ = "0.1.0"
