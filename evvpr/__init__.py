"""evvpr: event cameras and visual place recognition."""

from evvpr.events import Events, SensorSize, concatenate

__version__ = "0.1.0"
__all__ = ["Events", "SensorSize", "concatenate", "__version__"]
