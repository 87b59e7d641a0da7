"""evvpr's event-camera simulator: frames or HDR radiance in, DVS events out.

The pixel model (v2e's lin-log brightness, photoreceptor low-pass, mismatch, leak,
shot noise, hot pixels, refractory period; ESIM's interpolated crossing times) is
written out in :mod:`sim.pixel`.
"""

from sim.files import SimSummary, simulate_file, simulate_to_h5
from sim.frames import (
    ArrayFrames,
    FrameSource,
    ImageFolderFrames,
    RadianceFrames,
    Upsampler,
    VideoFrames,
    open_frames,
    read_timestamps,
    to_radiance,
    to_uint8,
)
from sim.pixel import PRESETS, PixelConfig, inverse_lin_log, lin_log, preset
from sim.simulator import EventSimulator, Windows, simulate, simulate_windows

__all__ = [
    "PixelConfig", "PRESETS", "preset", "lin_log", "inverse_lin_log",
    "EventSimulator", "simulate", "simulate_windows", "Windows", "simulate_to_h5", "simulate_file", "SimSummary",
    "FrameSource", "VideoFrames", "ImageFolderFrames", "ArrayFrames", "RadianceFrames", "open_frames",
    "read_timestamps", "to_radiance", "to_uint8", "Upsampler",
]
