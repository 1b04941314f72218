"""The whole suite runs under the project's thread policy, whatever the caller's environment: renderers sets it on
import (renderers/threads.py), and this conftest is imported before any test module starts torch."""
import renderers  # noqa: F401
