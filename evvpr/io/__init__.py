"""Reading and writing event recordings.

Every reader registers itself in :data:`FORMATS`; :func:`open_source` opens any of
them and :func:`read` loads one whole. Readers import their decoding libraries only
when a file is opened. :mod:`evvpr.io.convert` converts any of them to the native
HDF5 layout (:func:`~evvpr.io.convert.convert`, ``evvpr convert``) and summarises
them; :mod:`evvpr.io.manifest` reads the index of a synthetic world.
"""

# Importing a reader module registers its formats, in this order of sniffing.
from evvpr.io import h5, aedat4, prophesee, aedat_legacy, ddd, rosbag, v2e, text, gps  # noqa: F401, I001
from evvpr.io.formats import FORMATS, FormatSpec, detect_format, open_source
from evvpr.io.source import Chunk, Frames, Gps, Imu, Recording, Source, Triggers, gather

__all__ = [
    "FORMATS", "FormatSpec", "detect_format", "open_source", "read",
    "Chunk", "Frames", "Gps", "Imu", "Recording", "Source", "Triggers", "gather",
]


def read(path, *, format=None, size=None) -> Recording:
    """Load a whole recording of any registered format into memory."""
    return gather(open_source(path, format=format, size=size))
