"""phonedeblur: remove hand-shake blur from smartphone photos with the gyro and nearby frames.

Conventions (time, frames, units) are those of ``DESIGN.md`` and are stated once, in the
docstrings of :mod:`phonedeblur.model`.
"""

__version__ = "0.1.0"


__all__ = ["__version__"]
