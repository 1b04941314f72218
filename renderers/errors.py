"""The renderers' input error: names the input, what is wrong, and what to do."""


class RenderInputError(ValueError):
    """Bad input to a camera, scene or renderer (wrong shape, non-finite value, unsupported option)."""
